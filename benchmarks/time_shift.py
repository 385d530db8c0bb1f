"""The camera's clock against the IMU's: the ATE of flights whose images are stamped by a
clock off the IMU's, with the shift ignored and with it given (``camera.time_shift_s``),
against the same flight on one clock.

    python benchmarks/time_shift.py [--seeds 1 2 3 4] [--euroc-seeds 1]
                                    [--shifts-ms -20 5 10 20 40] [--backend fixed_lag]
                                    [--workers 2] [--json out.json]

Flights: synthetic room flights of 30 s, and 60 s of the real-IMU MH_01 and V1_01
sequences from 20 s in (shared/data, synthesized tracks). Every image is stamped
``shift`` early (t_imu = t_cam + shift, Kalibr's ``timeshift_cam_imu``; negative: the
camera's clock ahead) and delivered when it was taken.
"""
from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.core.types import ImuSample
from vio_backend.eval.metrics import ate
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed

from flights import ratio_row, recording_of, write_results

def run_one(job: tuple[str, int, float, bool, str]) -> float | None:
    """ATE [m] of one flight, its images stamped ``shift_ms`` early, the shift given or
    not."""
    kind, seed, shift_ms, given, backend = job
    recording = recording_of(kind, seed)
    shift_ns = round(shift_ms * 1e6)
    estimator = Estimator(Config({"backend": backend,
                                  "camera.time_shift_s": shift_ms / 1e3 if given else 0.0}))
    outputs = []
    for event in feed.events(recording):
        if isinstance(event, ImuSample):
            outputs += estimator.add_imu(event)
        else:
            outputs += estimator.add_features(replace(event, t_ns=event.t_ns - shift_ns))
    if not outputs:
        return None
    return ate(trajectory_of(outputs), recording.groundtruth).rmse_m


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4])
    parser.add_argument("--euroc-seeds", type=int, nargs="*", default=[1])
    parser.add_argument("--shifts-ms", type=float, nargs="+", default=[-20.0, 5.0, 10.0, 20.0, 40.0])
    parser.add_argument("--backend", default="fixed_lag", choices=("fixed_lag", "isam2"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json")
    args = parser.parse_args()
    flights = [("synthetic", s) for s in args.seeds]
    flights += [(kind, s) for kind in ("MH_01_easy", "V1_01_easy") for s in args.euroc_seeds]
    given = max(args.shifts_ms, key=abs)
    jobs = [(kind, seed, 0.0, False, args.backend) for kind, seed in flights]
    jobs += [(kind, seed, ms, False, args.backend) for kind, seed in flights
             for ms in args.shifts_ms]
    jobs += [(kind, seed, given, True, args.backend) for kind, seed in flights]
    with ProcessPoolExecutor(args.workers) as pool:
        results = dict(zip(jobs, pool.map(run_one, jobs)))
    clean = {(kind, seed): results[(kind, seed, 0.0, False, args.backend)]
             for kind, seed in flights}
    print("| flights | shift | ATE min – max [m] | × one clock: min – median – max |")
    print("|---|---|---|---|")
    for kind in dict.fromkeys(kind for kind, _ in flights):
        rows = [(ms, False) for ms in [0.0] + args.shifts_ms] + [(given, True)]
        for ms, is_given in rows:
            runs = [(job, a) for job, a in results.items()
                    if job[0] == kind and job[2] == ms and job[3] == is_given]
            label = "none" if ms == 0 else f"{ms:+g} ms, {'given' if is_given else 'ignored'}"
            print(ratio_row(kind, label, [a for _, a in runs],
                            [clean[(job[0], job[1])] for job, _ in runs]))
    if args.json:
        write_results(args.json, results, ("flight", "seed", "shift_ms", "given", "backend"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
