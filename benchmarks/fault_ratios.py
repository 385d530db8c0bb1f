"""Data faults on real-IMU flights: the ATE of each flight with a fault against the same
flight (the same seed) without it.

    python benchmarks/fault_ratios.py [--faults track-switches outliers frame-drop]
                                      [--seeds 1 2 3 4 5 6] [--backend fixed_lag]
                                      [--workers 2] [--json out.json]

Flights: 60 s of MH_01 and V1_01 from 20 s in (shared/data: the real IMU, synthesized
tracks; V1_01 scored against RPNG's vicon2gt truth, whose tilt the sequence's own truth
lacks), the fault from 20 s into the cut with its default parameters. Each bag is written
and replayed through the command line (``vio-backend simulate``, then ``vio-backend
replay``), as the README's commands do, in a temporary directory. Prints each flight's
ratios and their min – median – max.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import statistics
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from vio_backend import cli

from flights import EUROC, write_results

FLIGHTS = ("MH_01_easy", "V1_01_easy")
VICON2GT = EUROC / "V1_01_easy" / "extra" / "groundtruth_vicon2gt_openvins.csv"


def run_one(job: tuple[str, int, str, str, str]) -> float | None:
    """ATE [m] of one flight with ``fault`` ("" for none); None if the replay failed."""
    flight, seed, fault, backend, root = job
    bag = Path(root) / f"{flight}-{seed}-{fault or 'clean'}"
    simulate = ["simulate", str(bag), "--euroc", str(EUROC / flight), "--start-offset",
                "20", "--duration", "60", "--seed", str(seed)]
    if flight == "V1_01_easy":
        simulate += ["--groundtruth", str(VICON2GT)]
    if fault:
        simulate += ["--fault", f"{fault}:start=20"]
    out = bag.with_name(bag.name + "-out")
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        if cli.main(simulate) != 0:
            return None
        if cli.main(["replay", str(bag), "--out", str(out), "--backend", backend,
                     "--quiet"]) != 0:
            return None
    return json.loads((out / "metrics.json").read_text())["ate_rmse_m"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--faults", nargs="+", default=["track-switches", "outliers",
                                                        "frame-drop"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6])
    parser.add_argument("--backend", default="fixed_lag", choices=("fixed_lag", "isam2"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as root:
        jobs = [(flight, seed, fault, args.backend, root) for flight in FLIGHTS
                for seed in args.seeds for fault in ["", *args.faults]]
        with ProcessPoolExecutor(args.workers) as pool:
            results = dict(zip(jobs, pool.map(run_one, jobs)))
    ate = {job[:3]: value for job, value in results.items()}
    print("| fault | flights | ATE / clean, per seed | min – median – max |")
    print("|---|---|---|---|")
    for fault in args.faults:
        for flight in FLIGHTS:
            ratios = [ate[(flight, s, fault)] / ate[(flight, s, "")] if ate[(flight, s, fault)]
                      and ate[(flight, s, "")] else None for s in args.seeds]
            known = [r for r in ratios if r is not None]
            cells = ", ".join("failed" if r is None else f"{r:.2f}" for r in ratios)
            summary = (f"{min(known):.2f} – {statistics.median(known):.2f} – {max(known):.2f}"
                       if known else "")
            print(f"| {fault} | {flight}, seeds {args.seeds[0]}–{args.seeds[-1]} | {cells} | "
                  f"{summary} |")
    if args.json:
        write_results(args.json, {job[:4]: value for job, value in results.items()},
                      ("flight", "seed", "fault", "backend"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
