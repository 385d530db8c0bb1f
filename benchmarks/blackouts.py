"""Camera blackouts: the ATE of flights whose images stop for 1-3 s, against the same
flight without the blackout.

    python benchmarks/blackouts.py [--seeds 1 2 3 4 5 6] [--durations 1 2 3]
                                   [--euroc-seeds 1 2] [--backend fixed_lag]
                                   [--workers 2] [--json out.json]

Flights: synthetic room flights of 30 s (blackouts at 12 and 18 s), and 60 s of the
real-IMU MH_01 and V1_01 sequences from 20 s in (shared/data, synthesized tracks;
blackouts 20 and 40 s into the cut). The IMU goes on through the blackout; the images are
skipped, as a stalled front-end or a covered lens would leave them. Prints, per flight
kind and blackout length, the ATE range and the ratio to the clean run (min, median,
max) over seeds and placements.
"""
from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor

from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.core.types import ImuSample
from vio_backend.eval.metrics import ate
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed

from flights import ratio_row, recording_of, write_results

# flight kind: blackout starts [s from the recording's start]
PLACEMENTS = {"synthetic": (12.0, 18.0), "MH_01_easy": (20.0, 40.0),
              "V1_01_easy": (20.0, 40.0)}


def run_one(job: tuple[str, int, float, float, str]) -> float | None:
    """ATE [m] of one flight with a blackout of ``duration`` s at ``at`` s (0: none)."""
    kind, seed, at, duration, backend = job
    recording = recording_of(kind, seed)
    t0 = int(recording.imu_t_ns[0])
    lo, hi = t0 + int(at * 1e9), t0 + int((at + duration) * 1e9)
    outputs = feed.run(Estimator(Config({"backend": backend})), recording,
                       skip=lambda e: not isinstance(e, ImuSample) and lo <= e.t_ns < hi)
    if not outputs:
        return None
    return ate(trajectory_of(outputs), recording.groundtruth).rmse_m


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6])
    parser.add_argument("--euroc-seeds", type=int, nargs="*", default=[1, 2])
    parser.add_argument("--durations", type=float, nargs="+", default=[1.0, 2.0, 3.0])
    parser.add_argument("--backend", default="fixed_lag", choices=("fixed_lag", "isam2"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json")
    args = parser.parse_args()
    flights = [("synthetic", s) for s in args.seeds]
    flights += [(kind, s) for kind in ("MH_01_easy", "V1_01_easy") for s in args.euroc_seeds]
    jobs = [(kind, seed, 0.0, 0.0, args.backend) for kind, seed in flights]
    jobs += [(kind, seed, at, d, args.backend) for kind, seed in flights
             for at in PLACEMENTS[kind] for d in args.durations]
    with ProcessPoolExecutor(args.workers) as pool:
        results = dict(zip(jobs, pool.map(run_one, jobs)))
    clean = {(kind, seed): results[(kind, seed, 0.0, 0.0, args.backend)]
             for kind, seed in flights}
    print("| flights | blackout | ATE min – max [m] | × clean: min – median – max |")
    print("|---|---|---|---|")
    for kind in dict.fromkeys(kind for kind, _ in flights):
        for d in args.durations:
            runs = [(job, ate_m) for job, ate_m in results.items()
                    if job[0] == kind and job[3] == d]
            print(ratio_row(kind, f"{d:g} s", [a for _, a in runs],
                            [clean[(job[0], job[1])] for job, _ in runs]))
    if args.json:
        write_results(args.json, results, ("flight", "seed", "at_s", "duration_s", "backend"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
