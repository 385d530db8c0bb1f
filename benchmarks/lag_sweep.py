"""Fixed-lag accuracy across window lengths and keyframe rates, against iSAM2 at each rate.

    python benchmarks/lag_sweep.py [--duration 30] [--seed 3] [--json out.json]

Keyframes are forced to a fixed rate (5, 10, 20 Hz: every 4th, 2nd or every image of the
20 Hz camera) and the window is 1, 2 or 3 s. Each fixed-lag ATE is compared with iSAM2's
on the same recording at the same keyframe rate; the target is a ratio of at most 1.25.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.eval.metrics import ate
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import synthetic_recording
from vio_backend.sim.features import TrackParams

RATES_HZ = (5.0, 10.0, 20.0)
LAGS_S = (1.0, 2.0, 3.0)


def keyframe_rate(rate_hz: float) -> dict:
    period = 1.0 / rate_hz - 1e-3  # just under the period, so image jitter cannot skip one
    return {"keyframe.min_interval_s": period, "keyframe.max_interval_s": period,
            "keyframe.min_parallax_px": 1e9, "keyframe.min_tracked_ratio": 0.0}


def run(overrides: dict, recording) -> tuple[float, int]:
    estimator = Estimator(Config(overrides))
    outputs = feed.run(estimator, recording)
    return ate(trajectory_of(outputs), recording.groundtruth).rmse_m, estimator.stats.solver_failures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--json")
    args = parser.parse_args()
    recording = synthetic_recording(Config(), TrackParams(), seed=args.seed,
                                    duration_s=args.duration)
    rows = []
    print("| keyframe rate | isam2 ATE [m] | lag 1 s | lag 2 s | lag 3 s |")
    print("|---|---|---|---|---|")
    for rate in RATES_HZ:
        full, _ = run({"backend": "isam2", **keyframe_rate(rate)}, recording)
        cells = []
        for lag in LAGS_S:
            # the window by time alone: the bound on its keyframes would cut the long lags
            fixed, failures = run({"backend": "fixed_lag", "fixed_lag.lag_s": lag,
                                   "fixed_lag.max_keyframes": 0, **keyframe_rate(rate)},
                                  recording)
            rows.append({"rate_hz": rate, "lag_s": lag, "isam2_ate_m": full,
                         "fixed_lag_ate_m": fixed, "ratio": fixed / full,
                         "solver_failures": failures})
            cells.append(f"{fixed:.3f} ({fixed / full:.2f}x)")
        print(f"| {rate:.0f} Hz | {full:.3f} | " + " | ".join(cells) + " |", flush=True)
    worst = max(r["ratio"] for r in rows)
    print(f"worst fixed_lag / isam2 ratio: {worst:.2f} (target <= 1.25)")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
