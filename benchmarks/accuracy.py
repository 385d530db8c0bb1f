"""ATE of configuration variants against the default, on several inputs at once.

    python benchmarks/accuracy.py [-o KEY=VALUE ...] ... [--seeds 6] [--first-seed 1]
                                  [--duration 30] [--flight room|hover|slow|corridor]
                                  [--track-life 30] [--tracks 120] [--euroc V1_02_medium ...]
                                  [--euroc-motion ALL]
                                  [--bag-copies 8] [--workers 2] [--json out.json]

Each ``-o`` group is one variant (``-o fixed_lag.max_landmarks=30 -o backend=isam2`` is two
variants; ``-o 'a=1,b=2'`` sets two parameters in one). Every variant runs on the same
inputs as the default configuration:
- seeded synthetic flights (``--seeds`` from ``--first-seed``, ``--duration`` s each) of
  one kind (``--flight``, see FLIGHTS: the room flight, or low excitation: a hover, a slow
  flight, a corridor at constant speed), with ``--tracks`` tracks per image of
  ``--track-life`` images' mean life,
- real-IMU EuRoC sequences from shared/data with synthesized tracks (``--euroc``),
- EuRoC flights flown again from their ground truth's fitted motion, with a synthesized IMU
  and tracks (``--euroc-motion``; eight of the eleven have no IMU of their own),
- the bundled bag, and with ``--bag-copies N`` N copies of it, copy s with a few IMU
  samples set to NaN after 22 s, placed by seed s: the bag's own run-to-run spread (the
  estimator's discrete decisions move its ATE by several percent on such a change).
A change that only holds on one bag does not hold, so the figures are per input and the
summary is the median and the worst of the per-input ratios variant / default.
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
from dataclasses import replace
from pathlib import Path

import yaml

from vio_backend import cli
from vio_backend.core.config import Config, load_config
from vio_backend.core.estimator import Estimator
from vio_backend.eval.metrics import ate
from vio_backend.replay import run_replay, trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import euroc_recording, synthetic_recording
from vio_backend.sim.features import TrackParams
from vio_backend.sim.trajectory import MotionSpec, flight

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "mh01_features"
EUROC = REPO.parent / "shared" / "data" / "euroc"
EUROC_SEQUENCES = ["MH_01_easy", "MH_02_easy", "MH_03_medium", "MH_04_difficult",
                   "MH_05_difficult", "V1_01_easy", "V1_02_medium", "V1_03_difficult",
                   "V2_01_easy", "V2_02_medium", "V2_03_difficult"]
# the synthetic flights, as `vio-backend simulate --synthetic` makes them with
# --speed-scale, --rotation-scale and --corridor (README, "Low excitation")
FLIGHTS: dict[str, MotionSpec] = {
    "room": flight(),
    "hover": flight(0.05, 0.1),
    "slow": flight(0.2, 0.1),
    "corridor": replace(flight(0.05, 0.1), cruise=(1.0, 0.0, 0.0)),
}
# kind, name, overrides, duration, flight, track life, tracks per image
Job = tuple[str, str, dict, float, str, float, int]


def parse_variant(text: str) -> dict:
    """'a=1,b=x' -> {'a': 1, 'b': 'x'} (values read as YAML scalars)."""
    variant = {}
    for item in text.split(","):
        key, _, value = item.partition("=")
        if not value:
            raise SystemExit(f"-o {text!r}: expected KEY=VALUE")
        variant[key.strip()] = yaml.safe_load(value)
    return variant


def run_one(job: Job) -> float:
    """ATE [m] of one input under one configuration (in a worker process)."""
    kind, name, overrides, duration, motion, life, per_frame = job
    if kind == "bag":
        with tempfile.TemporaryDirectory() as out:
            result = run_replay(name, out, load_config(None, overrides), stream=None)
        return float(result.metrics["ate_rmse_m"])
    if kind == "bag-copy":
        with tempfile.TemporaryDirectory() as tmp:
            bag = Path(tmp) / "copy"
            argv = ["simulate", str(bag), "--from-bag", str(BUNDLED), "--seed", name,
                    "--fault", "imu-nan:start=22"]
            with contextlib.redirect_stdout(io.StringIO()), \
                    contextlib.redirect_stderr(io.StringIO()):
                if cli.main(argv) != 0:
                    raise SystemExit(f"simulate {' '.join(argv)} failed")
            result = run_replay(bag, Path(tmp) / "out", load_config(None, overrides),
                                stream=None)
        return float(result.metrics["ate_rmse_m"])
    cfg = Config(overrides)
    if kind == "synthetic":
        recording = synthetic_recording(cfg, TrackParams(per_frame, life),
                                        seed=int(name), duration_s=duration,
                                        spec=FLIGHTS[motion])
    else:  # "euroc": its real IMU; "euroc-motion": an IMU synthesized from its motion
        recording = euroc_recording(EUROC / name, cfg, TrackParams(), seed=1,
                                    imu_from_groundtruth=kind == "euroc-motion")
    outputs = feed.run(Estimator(cfg), recording)
    return ate(trajectory_of(outputs), recording.groundtruth).rmse_m


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-o", dest="variants", action="append", default=[],
                        help="one variant: KEY=VALUE[,KEY=VALUE...]")
    parser.add_argument("--seeds", type=int, default=6)
    parser.add_argument("--first-seed", type=int, default=1,
                        help="the synthetic seeds are first-seed .. first-seed + seeds - 1")
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--flight", choices=sorted(FLIGHTS), default="room",
                        help="the synthetic flights' motion (default room)")
    parser.add_argument("--track-life", type=float, default=TrackParams.mean_lifetime_frames,
                        help="synthetic tracks' mean life [images] (default 30)")
    parser.add_argument("--tracks", type=int, default=TrackParams.target_per_frame,
                        help="synthetic tracks per image (default 120)")
    parser.add_argument("--euroc", nargs="*", default=["V1_02_medium"])
    parser.add_argument("--euroc-motion", nargs="*", default=[],
                        help="EuRoC sequences flown again: their ground truth's motion, with "
                             "a synthesized IMU (ALL: the eleven)")
    parser.add_argument("--no-bag", action="store_true", help="skip the bundled bag")
    parser.add_argument("--bag-copies", type=int, default=0,
                        help="also this many seeded near-copies of the bundled bag")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json")
    args = parser.parse_args()
    variants = [{}] + [parse_variant(v) for v in args.variants]
    inputs = [("synthetic", str(s))
              for s in range(args.first_seed, args.first_seed + args.seeds)]
    inputs += [("euroc", name) for name in args.euroc]
    motion = EUROC_SEQUENCES if args.euroc_motion == ["ALL"] else args.euroc_motion
    inputs += [("euroc-motion", name) for name in motion]
    inputs += [] if args.no_bag else [("bag", str(BUNDLED))]
    inputs += [("bag-copy", str(s)) for s in range(1, args.bag_copies + 1)]
    jobs = [(kind, name, variant, args.duration, args.flight, args.track_life, args.tracks)
            for variant in variants for kind, name in inputs]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(run_one, jobs))
    table = [results[i * len(inputs):(i + 1) * len(inputs)] for i in range(len(variants))]
    labels = ["default"] + args.variants
    names = [{"bag": "bundled bag", "bag-copy": f"bag copy {name}",
              "euroc-motion": f"{name} (fitted motion)"}.get(kind, name)
             for kind, name in inputs]
    print("| variant | " + " | ".join(f"{'seed ' if k == 'synthetic' else ''}{n}"
                                      for (k, _), n in zip(inputs, names))
          + " | median ratio | worst ratio |")
    print("|---" * (len(inputs) + 3) + "|")
    summary = []
    for label, row in zip(labels, table):
        ratios = [a / b for a, b in zip(row, table[0])]
        summary.append({"variant": label, "ate_m": dict(zip(names, row)),
                        "median_ratio": statistics.median(ratios), "worst_ratio": max(ratios)})
        print(f"| {label} | " + " | ".join(f"{a:.4f}" for a in row)
              + f" | {statistics.median(ratios):.3f} | {max(ratios):.3f} |")
    copies = [i for i, (kind, _) in enumerate(inputs) if kind == "bag-copy"]
    for label, row, entry in zip(labels, table, summary):
        if copies and label != "default":
            ratios = [row[i] / table[0][i] for i in copies]
            entry["bag_copies_median_ratio"] = statistics.median(ratios)
            print(f"{label}: over the {len(copies)} bag copies, median ratio "
                  f"{statistics.median(ratios):.3f} ({min(ratios):.3f}-{max(ratios):.3f}), "
                  f"median ATE {statistics.median(row[i] for i in copies):.4f} m against "
                  f"{statistics.median(table[0][i] for i in copies):.4f} m")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
