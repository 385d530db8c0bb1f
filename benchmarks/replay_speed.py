"""Replay speed on a bag: real-time factor and per-keyframe update time.

    python benchmarks/replay_speed.py [BAG] [--runs 3] [--backend isam2] [--json out.json]

Prints medians over several runs. As a baseline measured in the same run, it also times
reading and converting every message of the bag (what any replay must pay), so the ratio
shows what the estimator itself costs on this machine, whatever its speed today.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from vio_backend.core.config import load_config
from vio_backend.io.bag import read_messages
from vio_backend.io.messages import features_from_msg, imu_from_msg
from vio_backend.replay import TOPIC_FEATURES, TOPIC_IMU, run_replay

DEFAULT_BAG = Path(__file__).resolve().parents[1] / "bags" / "mh01_features"


def read_only(bag: Path) -> float:
    start = time.perf_counter()
    for topic, _, _, msg in read_messages(bag, [TOPIC_IMU, TOPIC_FEATURES]):
        imu_from_msg(msg) if topic == TOPIC_IMU else features_from_msg(msg)
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", nargs="?", default=str(DEFAULT_BAG))
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--backend", default="fixed_lag")
    parser.add_argument("--max-features", type=int)
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()
    overrides = {"backend": args.backend}
    if args.max_features:
        overrides["tracks.max_features"] = args.max_features
    cfg = load_config(None, overrides)
    runs = []
    for i in range(args.runs):
        baseline = read_only(Path(args.bag))
        with tempfile.TemporaryDirectory() as out:
            result = run_replay(args.bag, out, cfg, stream=None)
        m = result.metrics
        runs.append({"read_s": baseline, "wall_s": m["wall_time_s"],
                     "realtime_factor": m["realtime_factor"],
                     "p50_ms": m["keyframe_update_ms"]["p50"],
                     "p99_ms": m["keyframe_update_ms"]["p99"],
                     "max_ms": m["keyframe_update_ms"]["max"],
                     "ate_rmse_m": m["ate_rmse_m"], "keyframes": m["num_keyframes"]})
        print(f"run {i + 1}: wall {runs[-1]['wall_s']:.1f} s (reading alone {baseline:.1f} s), "
              f"{runs[-1]['realtime_factor']:.2f}x real time, p50 {runs[-1]['p50_ms']:.1f} ms, "
              f"p99 {runs[-1]['p99_ms']:.1f} ms", file=sys.stderr)
    summary = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
    summary["wall_over_read"] = statistics.median(r["wall_s"] / r["read_s"] for r in runs)
    summary.update(bag=str(args.bag), backend=args.backend, runs=args.runs,
                   max_features=cfg["tracks.max_features"])
    print(f"median of {args.runs}: {summary['realtime_factor']:.2f}x real time, "
          f"keyframe update p50 {summary['p50_ms']:.1f} ms, p99 {summary['p99_ms']:.1f} ms, "
          f"max {summary['max_ms']:.0f} ms, "
          f"wall / read-only {summary['wall_over_read']:.1f}, ATE {summary['ate_rmse_m']:.3f} m")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
