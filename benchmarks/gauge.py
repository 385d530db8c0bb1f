"""Yaw is unobservable in VIO: does the published yaw variance ever shrink?

    python benchmarks/gauge.py [--duration 30] [--yaw-prior 0.05] [--seeds 1 2 3 4]
                               [--bag bags/mh01_features] [--workers 2] [--json out.json]

Runs seeded synthetic recordings (and, with ``--bag``, a recorded bag through the same
replay as ``vio-backend replay``) per configuration, with the initial yaw/position prior
set to ``--yaw-prior`` (rad and m; the default configuration uses 1e-3, where the growth
from gyro noise hides the effect). No measurement observes yaw, so a consistent
estimator's yaw σ never drops below its start; whatever it loses is spurious information.
Prints min / start of the published yaw σ per input, and the ATE with that loose prior.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from vio_backend.core.config import Config, load_config
from vio_backend.core.covariance import pose_cov_gtsam_to_ros
from vio_backend.core.estimator import Estimator
from vio_backend.eval.metrics import ate
from vio_backend.replay import run_replay, trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import synthetic_recording
from vio_backend.sim.features import TrackParams

CONFIGS = {
    "isam2": {"backend": "isam2"},
    "fixed_lag (FEJ, all states: the default)": {"backend": "fixed_lag"},
    "fixed_lag (FEJ, landmarks only)": {"backend": "fixed_lag",
                                        "fixed_lag.fej_states": "landmarks"},
    "fixed_lag (no FEJ)": {"backend": "fixed_lag", "fixed_lag.fej": False},
}


def _yaw_deg(outputs) -> np.ndarray:
    return np.degrees(np.sqrt([pose_cov_gtsam_to_ros(o.estimate.pose_cov, o.estimate.R_WB)[5, 5]
                               for o in outputs]))


def _figures(outputs, ate_m: float | None) -> dict:
    yaw = _yaw_deg(outputs)
    return {"start": yaw[0], "min": yaw.min(), "end": yaw[-1], "ratio": yaw.min() / yaw[0],
            "ate_m": ate_m}


def _synthetic(name: str, yaw_prior: float, seed: int, duration: float) -> dict:
    cfg = Config({**CONFIGS[name], "init.yaw_position_sigma": yaw_prior})
    recording = synthetic_recording(cfg, TrackParams(), seed=seed, duration_s=duration)
    outputs = feed.run(Estimator(cfg), recording)
    return _figures(outputs, ate(trajectory_of(outputs), recording.groundtruth).rmse_m)


def _bag(name: str, yaw_prior: float, bag: str) -> dict:
    cfg = load_config(None, {**CONFIGS[name], "init.yaw_position_sigma": yaw_prior})
    with tempfile.TemporaryDirectory() as out:
        result = run_replay(bag, out, cfg, stream=None)
    return _figures(result.outputs, result.metrics.get("ate_rmse_m"))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--yaw-prior", type=float, default=0.05)
    parser.add_argument("--seeds", type=int, nargs="*", default=[3])
    parser.add_argument("--bag", help="also replay this bag (its /groundtruth scores it)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json")
    args = parser.parse_args()
    inputs = [f"seed {s}" for s in args.seeds] + ([Path(args.bag).name] if args.bag else [])
    jobs = {}
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for name in CONFIGS:
            for seed in args.seeds:
                jobs[name, f"seed {seed}"] = pool.submit(_synthetic, name, args.yaw_prior,
                                                         seed, args.duration)
            if args.bag:
                jobs[name, Path(args.bag).name] = pool.submit(_bag, name, args.yaw_prior,
                                                              args.bag)
        report = {key: job.result() for key, job in jobs.items()}
    print(f"yaw prior {args.yaw_prior} rad; synthetic runs of {args.duration:.0f} s")
    print("yaw σ min / start (ATE with that prior):")
    print("| backend | " + " | ".join(inputs) + " |")
    print("|---|" + "---|" * len(inputs))
    for name in CONFIGS:
        cells = [f"{report[name, i]['ratio']:.3f} ({report[name, i]['ate_m']:.3f} m)"
                 for i in inputs]
        print(f"| {name} | " + " | ".join(cells) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(
            {f"{name} / {i}": value for (name, i), value in report.items()}, indent=2,
            default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
