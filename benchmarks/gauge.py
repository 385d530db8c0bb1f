"""Yaw is unobservable in VIO: does the published yaw variance ever shrink?

    python benchmarks/gauge.py [--duration 30] [--yaw-prior 0.05] [--json out.json]

Runs one seeded synthetic recording per configuration with the initial yaw/position prior
set to ``--yaw-prior`` (rad and m; the default configuration uses 1e-3, where the growth
from gyro noise hides the effect). No measurement observes yaw, so a consistent
estimator's yaw σ never drops below its start; whatever it loses is spurious information.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from vio_backend.core.config import Config
from vio_backend.core.covariance import pose_cov_gtsam_to_ros
from vio_backend.core.estimator import Estimator
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import synthetic_recording
from vio_backend.sim.features import TrackParams

CONFIGS = {
    "isam2": {"backend": "isam2"},
    "fixed_lag (FEJ)": {"backend": "fixed_lag"},
    "fixed_lag (FEJ, all states)": {"backend": "fixed_lag", "fixed_lag.fej_states": "all"},
    "fixed_lag (no FEJ)": {"backend": "fixed_lag", "fixed_lag.fej": False},
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--yaw-prior", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--json")
    args = parser.parse_args()
    report = {}
    print(f"yaw prior {args.yaw_prior} rad, {args.duration:.0f} s synthetic, seed {args.seed}")
    print("| backend | yaw σ start [deg] | min | end | min / start |")
    print("|---|---|---|---|---|")
    for name, overrides in CONFIGS.items():
        cfg = Config({**overrides, "init.yaw_position_sigma": args.yaw_prior})
        recording = synthetic_recording(cfg, TrackParams(), seed=args.seed,
                                        duration_s=args.duration)
        outputs = feed.run(Estimator(cfg), recording)
        yaw = np.degrees(np.sqrt([pose_cov_gtsam_to_ros(o.estimate.pose_cov,
                                                        o.estimate.R_WB)[5, 5] for o in outputs]))
        report[name] = {"start": yaw[0], "min": yaw.min(), "end": yaw[-1],
                        "ratio": yaw.min() / yaw[0]}
        print(f"| {name} | {yaw[0]:.3f} | {yaw.min():.3f} | {yaw[-1]:.3f} | "
              f"{yaw.min() / yaw[0]:.3f} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
