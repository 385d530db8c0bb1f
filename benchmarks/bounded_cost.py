"""Does the fixed-lag window keep its cost bounded? Per-keyframe update time and memory
minute by minute over a long synthetic run.

    python benchmarks/bounded_cost.py [--minutes 10] [--backend fixed_lag] [-o KEY=VALUE ...]
                                      [--json out.json]

The baseline is the second minute of the same run (the first holds the static start and
initialization); the figure of merit is the ratio of the last minute's median update
time to it (bounded: close to 1) and the resident memory at the end of each minute.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import yaml

from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.core.types import ImuSample
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import synthetic_recording
from vio_backend.sim.features import TrackParams


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=int, default=10)
    parser.add_argument("--backend", default="fixed_lag")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("-o", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="a parameter to override (repeatable)")
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()
    overrides = {key: yaml.safe_load(value) for key, _, value in
                 (item.partition("=") for item in args.overrides)}
    cfg = Config({"backend": args.backend, **overrides})
    recording = synthetic_recording(cfg, TrackParams(), seed=args.seed,
                                    duration_s=60.0 * args.minutes)
    estimator = Estimator(cfg)
    t0 = int(recording.imu_t_ns[0])
    per_minute: dict[int, list[float]] = {}
    memory: dict[int, float] = {}
    minute = 0
    for event in feed.events(recording):
        outputs = (estimator.add_imu(event) if isinstance(event, ImuSample)
                   else estimator.add_features(event))
        for output in outputs:
            m = int((output.estimate.t_ns - t0) // 60_000_000_000)
            per_minute.setdefault(m, []).append(output.update_ms)
        now = int((event.t_ns - t0) // 60_000_000_000)
        if now != minute:
            memory[minute] = rss_mb()
            print(f"minute {minute + 1}: {len(per_minute.get(minute, []))} keyframes, "
                  f"p50 {np.median(per_minute.get(minute, [np.nan])):.1f} ms, "
                  f"RSS {memory[minute]:.0f} MB", file=sys.stderr, flush=True)
            minute = now
    memory[minute] = rss_mb()
    rows = []
    print("| minute | keyframes | update p50 [ms] | p99 [ms] | RSS [MB] |")
    print("|---|---|---|---|---|")
    for m in sorted(k for k in per_minute if k < args.minutes):  # whole minutes only
        v = per_minute[m]
        rows.append({"minute": m + 1, "keyframes": len(v), "p50_ms": float(np.median(v)),
                     "p99_ms": float(np.percentile(v, 99)), "rss_mb": memory.get(m)})
        print(f"| {m + 1} | {len(v)} | {rows[-1]['p50_ms']:.1f} | {rows[-1]['p99_ms']:.1f} | "
              f"{rows[-1]['rss_mb']:.0f} |")
    second, last = rows[1], rows[-1]
    ratio = last["p50_ms"] / second["p50_ms"]
    growth = last["rss_mb"] - second["rss_mb"]
    print(f"last minute / second minute median update time: {ratio:.2f} (target <= 1.3); "
          f"memory from minute 2 to the end: {growth:+.0f} MB; solver failures "
          f"{estimator.stats.solver_failures}")
    if args.json:
        Path(args.json).write_text(json.dumps({"backend": args.backend, "rows": rows,
                                               "ratio_last_over_second": ratio,
                                               "rss_growth_mb": growth}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
