"""Consistency and gauge behaviour per backend, over seeded synthetic runs with known truth.

    python benchmarks/consistency.py [--seeds 10] [--duration 30] [--json out.json]
    python benchmarks/consistency.py --euroc-motion V1_03_difficult V2_03_difficult ...

For each configuration (isam2; fixed_lag with the FEJ prior; fixed_lag with the
relinearized-prior ablation) it runs the same seeded synthetic recordings (or EuRoC
flights flown from their fitted motion, ``--euroc-motion``) and reports:
- mean NEES of the published keyframe pose (6-DoF, position, orientation), against the
  two-sided 95 % band of a consistent estimator's mean over that many runs;
- the published yaw standard deviation at the start, its minimum and at the end (yaw is
  unobservable: a consistent estimator's yaw variance never drops below its start value,
  and information gained there is spurious);
- ATE per backend.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from vio_backend.core.config import Config
from vio_backend.core.covariance import pose_cov_gtsam_to_ros
from vio_backend.core.estimator import Estimator
from vio_backend.eval.consistency import PublishedPose, pose_nees
from vio_backend.eval.metrics import ate, chi2_band
from vio_backend.eval.plots import plot_errors_with_bounds
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import euroc_recording, synthetic_recording
from vio_backend.sim.features import TrackParams

EUROC = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc"
CONFIGS = {
    "isam2": {"backend": "isam2"},
    "fixed_lag (FEJ, all states: the default)": {"backend": "fixed_lag"},
    "fixed_lag (FEJ, landmarks only)": {"backend": "fixed_lag",
                                        "fixed_lag.fej_states": "landmarks"},
    "fixed_lag (no FEJ)": {"backend": "fixed_lag", "fixed_lag.fej": False},
}


def run_one(overrides: dict, source: int | str, duration: float) -> dict:
    """One run: a synthetic flight of seed ``source``, or the EuRoC sequence of that name
    flown from its ground truth's fitted motion (whole, seed 1)."""
    cfg = Config(overrides)
    if isinstance(source, str):
        recording = euroc_recording(EUROC / source, cfg, TrackParams(), seed=1,
                                    imu_from_groundtruth=True)
    else:
        recording = synthetic_recording(cfg, TrackParams(), seed=source, duration_s=duration)
    start = time.perf_counter()
    outputs = feed.run(Estimator(cfg), recording)
    wall = time.perf_counter() - start
    published = [PublishedPose(o.estimate.t_ns, o.estimate.R_WB, o.estimate.p_WB,
                               pose_cov_gtsam_to_ros(o.estimate.pose_cov, o.estimate.R_WB))
                 for o in outputs]
    nees = pose_nees(published, recording.groundtruth)
    yaw_sd = np.degrees(np.sqrt([p.cov[5, 5] for p in published]))
    return {**nees.summary(), "yaw_sd_start_deg": float(yaw_sd[0]),
            "yaw_sd_min_deg": float(yaw_sd.min()), "yaw_sd_end_deg": float(yaw_sd[-1]),
            "ate_rmse_m": ate(trajectory_of(outputs), recording.groundtruth).rmse_m,
            "wall_s": wall, "nees": nees}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--plot-dir", help="write one error-vs-3-sigma plot per backend here")
    parser.add_argument("--only", action="append", choices=list(CONFIGS),
                        help="run only this configuration (repeatable)")
    parser.add_argument("--euroc-motion", nargs="+", metavar="SEQUENCE",
                        help="instead of synthetic flights: these EuRoC sequences (shared/data), "
                             "flown from their ground truth's fitted motion with a "
                             "synthesized IMU, each whole")
    args = parser.parse_args()
    seeds = args.euroc_motion or [100 + i for i in range(args.seeds)]
    args.seeds = len(seeds)
    band6 = chi2_band(6, args.seeds)
    band3 = chi2_band(3, args.seeds)
    report = {"seeds": seeds, "duration_s": args.duration, "band_pose": band6,
              "band_3dof": band3, "backends": {}}
    what = "EuRoC flights" if args.euroc_motion else f"runs of {args.duration:.0f} s"
    print(f"{args.seeds} {what}; 95 % band of the mean NEES: "
          f"6-DoF [{band6[0]:.2f}, {band6[1]:.2f}], 3-DoF [{band3[0]:.2f}, {band3[1]:.2f}]")
    print("| backend | pose NEES | position NEES | orientation NEES | in band (6-DoF) | "
          "yaw σ start / min / end [deg] | ATE [m] |")
    print("|---|---|---|---|---|---|---|")
    for name, overrides in CONFIGS.items():
        if args.only and name not in args.only:
            continue
        runs = []
        for seed in seeds:
            runs.append(run_one(overrides, seed, args.duration))
            print(f"  {name} {seed}: NEES {runs[-1]['pose_nees_mean']:.2f}, "
                  f"ATE {runs[-1]['ate_rmse_m']:.3f} m", file=sys.stderr)
        if args.plot_dir:
            n = runs[0]["nees"]
            Path(args.plot_dir).mkdir(parents=True, exist_ok=True)
            plot_errors_with_bounds(Path(args.plot_dir) / f"errors_{overrides['backend']}"
                                    f"{'' if overrides.get('fixed_lag.fej', True) else '_nofej'}.png",
                                    (n.t_ns - n.t_ns[0]) * 1e-9, n.errors, n.sigmas,
                                    title=f"{name}, seed {seeds[0]}")
        mean = {k: statistics.mean(r[k] for r in runs) for k in
                ("pose_nees_mean", "position_nees_mean", "orientation_nees_mean",
                 "yaw_sd_start_deg", "yaw_sd_min_deg", "yaw_sd_end_deg", "ate_rmse_m", "wall_s")}
        mean["pose_nees_in_band"] = band6[0] <= mean["pose_nees_mean"] <= band6[1]
        mean["yaw_variance_never_below_start"] = all(
            r["yaw_sd_min_deg"] >= r["yaw_sd_start_deg"] * (1 - 1e-6) for r in runs)
        report["backends"][name] = {"mean": mean, "runs": [
            {k: v for k, v in r.items() if k != "nees"} for r in runs]}
        print(f"| {name} | {mean['pose_nees_mean']:.2f} | {mean['position_nees_mean']:.2f} | "
              f"{mean['orientation_nees_mean']:.2f} | {'yes' if mean['pose_nees_in_band'] else 'no'} | "
              f"{mean['yaw_sd_start_deg']:.3f} / {mean['yaw_sd_min_deg']:.3f} / "
              f"{mean['yaw_sd_end_deg']:.3f} | {mean['ate_rmse_m']:.3f} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
