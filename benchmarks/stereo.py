"""Mono against stereo on the same inputs: ATE, scale error, NEES and time per keyframe.

    python benchmarks/stereo.py [--seeds 10] [--duration 30] [--backend fixed_lag ...]
                                [--no-bag] [--euroc V1_02_medium ...] [--workers 2]
                                [--json out.json]
    python benchmarks/stereo.py --speed 5 [--backend fixed_lag] [--json out.json]

Every input is a stereo recording; "mono" is the same recording with ``cameras.count`` 1,
which uses exactly its cam0 rows (the simulator draws cam1 from a stream of its own, so a
stereo recording's cam0 rows are those of the monocular one). Inputs:
- seeded synthetic room flights (``--seeds``, ``--duration`` s each, 120 tracks per image,
  10 % of the features per image without a cam1 match),
- the bundled stereo bag (``bags/mh01_stereo_features``, replayed as a host would),
- real-IMU EuRoC sequences from shared/data with synthesized stereo tracks (``--euroc``).
The time per keyframe of the two runs of one input is a paired ratio (stereo / mono).

``--speed N`` measures only time: the bundled stereo bag replayed N times with one camera
and N times with two, alternating, one at a time (run it on a quiet machine): medians of
the real-time factor and of the per-keyframe p50 and p99, and the median of the paired
p50 ratios.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from vio_backend.core.config import Config, default_config_path, load_config
from vio_backend.core.covariance import pose_cov_gtsam_to_ros
from vio_backend.core.estimator import Estimator
from vio_backend.eval.consistency import PublishedPose, pose_nees
from vio_backend.eval.metrics import ate, chi2_band, scale_error
from vio_backend.replay import run_replay, trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import euroc_recording, synthetic_recording
from vio_backend.sim.features import StereoParams, TrackParams

REPO = Path(__file__).resolve().parents[1]
STEREO_BAG = REPO / "bags" / "mh01_stereo_features"
EUROC = REPO.parent / "shared" / "data" / "euroc"


def _recording(kind: str, name: str, duration: float):
    cfg = Config({"cameras.count": 2})
    if kind == "synthetic":
        return synthetic_recording(cfg, TrackParams(), seed=int(name), duration_s=duration,
                                   stereo=StereoParams())
    return euroc_recording(EUROC / name, cfg, TrackParams(), seed=1, stereo=StereoParams())


def run_one(job: tuple[str, str, str, int, float]) -> dict:
    """One input, one backend, one camera count (in a worker process)."""
    kind, name, backend, cameras, duration = job
    overrides = {"backend": backend, "cameras.count": cameras}
    if kind == "bag":
        cfg = load_config(default_config_path(), overrides)
        with tempfile.TemporaryDirectory() as out:
            m = run_replay(STEREO_BAG, out, cfg, stream=None).metrics
        return {"ate_m": m["ate_rmse_m"], "scale_error": m["scale_error"],
                "p50_ms": m["keyframe_update_ms"]["p50"], "keyframes": m["num_keyframes"],
                "nees": None}
    recording = _recording(kind, name, duration)
    cfg = Config(overrides)
    outputs = feed.run(Estimator(cfg), recording)
    trajectory = trajectory_of(outputs)
    published = [PublishedPose(o.estimate.t_ns, o.estimate.R_WB, o.estimate.p_WB,
                               pose_cov_gtsam_to_ros(o.estimate.pose_cov, o.estimate.R_WB))
                 for o in outputs]
    nees = pose_nees(published, recording.groundtruth).summary()["pose_nees_mean"]
    return {"ate_m": ate(trajectory, recording.groundtruth).rmse_m,
            "scale_error": scale_error(trajectory, recording.groundtruth),
            "p50_ms": float(np.median([o.update_ms for o in outputs])),
            "keyframes": len(outputs), "nees": nees}


def speed(runs: int, backend: str) -> dict:
    """Alternating mono / stereo replays of the bundled stereo bag (see the docstring)."""
    rows: dict[int, list[dict]] = {1: [], 2: []}
    for i in range(runs):
        for cameras in (1, 2):
            cfg = load_config(default_config_path(), {"backend": backend,
                                                      "cameras.count": cameras})
            with tempfile.TemporaryDirectory() as out:
                m = run_replay(STEREO_BAG, out, cfg, stream=None).metrics
            rows[cameras].append({"realtime_factor": m["realtime_factor"],
                                  "p50_ms": m["keyframe_update_ms"]["p50"],
                                  "p99_ms": m["keyframe_update_ms"]["p99"],
                                  "ate_m": m["ate_rmse_m"]})
            print(f"run {i + 1}, {cameras} camera(s): {m['realtime_factor']:.2f}x real time, "
                  f"p50 {rows[cameras][-1]['p50_ms']:.1f} ms", file=sys.stderr, flush=True)
    summary = {("mono" if c == 1 else "stereo"): {k: statistics.median(r[k] for r in rows[c])
                                                 for k in rows[c][0]} for c in rows}
    summary["p50_ratio"] = statistics.median(s["p50_ms"] / m["p50_ms"]
                                             for m, s in zip(rows[1], rows[2]))
    summary.update(backend=backend, runs=runs)
    print(f"| {backend} | mono | {summary['mono']['realtime_factor']:.2f}x | "
          f"{summary['mono']['p50_ms']:.1f} | {summary['mono']['p99_ms']:.1f} |")
    print(f"| {backend} | stereo | {summary['stereo']['realtime_factor']:.2f}x | "
          f"{summary['stereo']['p50_ms']:.1f} | {summary['stereo']['p99_ms']:.1f} |")
    print(f"paired p50 ratio stereo / mono (median of {runs}): {summary['p50_ratio']:.2f}")
    return summary


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--backend", action="append", choices=("fixed_lag", "isam2"))
    parser.add_argument("--no-bag", action="store_true", help="leave out the bundled bag")
    parser.add_argument("--euroc", action="append", default=[], metavar="SEQUENCE")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--speed", type=int, metavar="N",
                        help="only time the bundled stereo bag, N runs each (see above)")
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()
    backends = args.backend or ["fixed_lag", "isam2"]
    if args.speed:
        report = {b: speed(args.speed, b) for b in backends}
        if args.json:
            Path(args.json).write_text(json.dumps(report, indent=2, sort_keys=True))
        return 0
    inputs = [("synthetic", str(100 + i)) for i in range(args.seeds)]
    inputs += [("euroc", name) for name in args.euroc]
    if not args.no_bag:
        inputs.append(("bag", STEREO_BAG.name))
    jobs = [(kind, name, backend, cameras, args.duration)
            for backend in backends for kind, name in inputs for cameras in (1, 2)]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(run_one, jobs))
    by_job = dict(zip([j[:4] for j in jobs], results))
    band = chi2_band(6, args.seeds)
    report: dict = {"duration_s": args.duration, "nees_band": band, "backends": {}}
    print(f"95 % band of the mean pose NEES over {args.seeds} runs: "
          f"[{band[0]:.2f}, {band[1]:.2f}]")
    print("| backend | input | ATE mono → stereo [m] | ratio | scale error mono → stereo "
          "| NEES mono → stereo | p50 mono → stereo [ms] | time ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for backend in backends:
        rows = []
        for kind, name in inputs:
            mono, stereo = by_job[(kind, name, backend, 1)], by_job[(kind, name, backend, 2)]
            row = {"input": f"{kind} {name}", "mono": mono, "stereo": stereo,
                   "ate_ratio": stereo["ate_m"] / mono["ate_m"],
                   "time_ratio": stereo["p50_ms"] / mono["p50_ms"]}
            rows.append(row)
            nees = ("–" if mono["nees"] is None
                    else f"{mono['nees']:.2f} → {stereo['nees']:.2f}")
            print(f"| {backend} | {row['input']} | {mono['ate_m']:.4f} → {stereo['ate_m']:.4f} "
                  f"| {row['ate_ratio']:.2f} | {100 * mono['scale_error']:+.2f} % → "
                  f"{100 * stereo['scale_error']:+.2f} % | {nees} | {mono['p50_ms']:.1f} → "
                  f"{stereo['p50_ms']:.1f} | {row['time_ratio']:.2f} |", flush=True)
        synthetic = [r for r in rows if r["input"].startswith("synthetic")]
        summary = {
            "ate_ratio_median": statistics.median(r["ate_ratio"] for r in rows),
            "ate_ratio_max": max(r["ate_ratio"] for r in rows),
            "stereo_scale_error_max": max(abs(r["stereo"]["scale_error"]) for r in rows),
            "time_ratio_median": statistics.median(r["time_ratio"] for r in rows),
        }
        if synthetic:
            for cams in ("mono", "stereo"):
                summary[f"{cams}_nees_mean"] = statistics.mean(r[cams]["nees"]
                                                               for r in synthetic)
        report["backends"][backend] = {"summary": summary, "rows": rows}
        print(f"{backend}: ATE ratio median {summary['ate_ratio_median']:.2f}, worst "
              f"{summary['ate_ratio_max']:.2f}; stereo |scale error| at most "
              f"{100 * summary['stereo_scale_error_max']:.2f} %; time ratio median "
              f"{summary['time_ratio_median']:.2f}"
              + (f"; mean NEES mono {summary['mono_nees_mean']:.2f}, stereo "
                 f"{summary['stereo_nees_mean']:.2f}" if synthetic else ""), file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
