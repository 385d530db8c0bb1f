"""Starts in motion on synthetic flights: time to init, handover errors and run ATE
against the same flight started from a 3 s rest, both scored over the same stretch of
the path (the moving run's span; the rest's own near-zero error does not flatter it).

    python benchmarks/init.py [--out init.json] [--seeds 1 2] [--duration 20]
    python benchmarks/init.py --cuts MH_01_easy:40 V1_01_easy:15 [--backend isam2]
    python benchmarks/init.py --cuts V2_03_difficult:30 ... --fitted-motion
    python benchmarks/init.py --stereo ...   (the same flights with stereo tracks)

Each cell is one flight (speed scale, tracks per frame, seed) started in full motion; the
rest start is the same path with a 3 s rest time-warped in before it. Prints a table and
writes it as JSON (``rest_start_whole_ate_m``: the rest run over all its motion, the
scoring before both runs were held to one stretch).

``--cuts SEQ:S`` instead cuts real-IMU EuRoC sequences (shared/data, synthesized tracks)
S seconds in, as a bag recorded from the middle of a flight would be: how the cut run
starts, and its ATE against the whole sequence's run over the same interval, each
aligned on its own. With ``--fitted-motion`` any of the eleven sequences is flown from
its ground truth's fitted motion with a synthesized IMU (``simulate
--imu-from-groundtruth``), and the handover's velocity and tilt errors are known too.
"""
from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.eval.metrics import ate
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import Recording, euroc_recording, synthetic_recording
from vio_backend.sim.features import StereoParams, TrackParams
from vio_backend.sim.trajectory import NS_PER_S, MotionSpec, SyntheticTrajectory, flight

REST_S = 3.0
EUROC = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc"


def handover(output, recording) -> tuple[float, float]:
    """Velocity error [m/s] (body frame) and tilt error [deg] of the first state."""
    est, gt = output.estimate, recording.groundtruth
    j = int(np.searchsorted(gt.t_ns, est.t_ns))
    R_true = gt.interpolate(gt.t_ns[j:j + 1]).rotations()[0]
    dv = float(np.linalg.norm(est.R_WB.T @ est.v_W - R_true.T @ gt.velocities[j]))
    up = np.array([0.0, 0.0, 1.0])
    return dv, float(np.degrees(np.arccos(np.clip((est.R_WB.T @ up) @ (R_true.T @ up), -1, 1))))


def motion_time(spec: MotionSpec, recording: Recording, outputs: list) -> np.ndarray:
    """The path time τ [ns from the recording's start] of each keyframe of a run on a
    time-warped flight."""
    t_s = np.array([(o.estimate.t_ns - recording.imu_t_ns[0]) / NS_PER_S for o in outputs])
    tau, _, _ = SyntheticTrajectory(spec).warp(t_s)
    return np.round(tau * NS_PER_S).astype(np.int64)


def cell(cfg: Config, speed: float, tracks: int, seed: int, duration: float) -> dict:
    params = TrackParams(target_per_frame=tracks)
    stereo = StereoParams() if cfg["cameras.count"] > 1 else None
    moving = synthetic_recording(cfg, params, seed, duration, flight(speed, moving_start=True),
                                 stereo=stereo)
    estimator = Estimator(cfg)
    wall = time.perf_counter()
    outputs = feed.run(estimator, moving)
    row = {"speed_scale": speed, "tracks": tracks, "seed": seed,
           "wall_s": round(time.perf_counter() - wall, 1)}
    info = estimator.init_info
    if info is None or not outputs:
        return row | {"init": None, "reason": estimator.reason}
    dv, tilt = handover(outputs[0], moving)
    row |= {"init": info.mode_used,
            "time_to_init_s": (outputs[0].estimate.t_ns - moving.frames[0].t_ns) / NS_PER_S,
            "attempts": info.attempts, "attempt_ms": info.duration_ms,
            "scale_sigma": info.scale_sigma, "velocity_error": dv, "gravity_error_deg": tilt,
            "stereo_pairs": info.stereo_pairs,
            "ate_m": ate(trajectory_of(outputs), moving.groundtruth).rmse_m}
    # The rest start is the same path with a rest warped in before it: its motion time τ(t)
    # lags its clock. It is flown long enough to cover the whole moving flight, and both
    # runs are scored over the same stretch of the path (the moving run's span), each
    # aligned on its own: ATE over different stretches does not compare, since drift
    # grows along the run.
    rest_spec = replace(flight(speed, moving_start=True), rest=(0.0, REST_S))
    rested = synthetic_recording(cfg, params, seed,
                                 duration + REST_S + rest_spec.rest_transition_s, rest_spec,
                                 stereo=stereo)
    rest_outputs = feed.run(Estimator(cfg), rested)
    span = [outputs[0].estimate.t_ns - moving.imu_t_ns[0],
            outputs[-1].estimate.t_ns - moving.imu_t_ns[0]]
    same = [o for o, tau in zip(rest_outputs, motion_time(rest_spec, rested, rest_outputs))
            if span[0] <= tau <= span[1]]
    row["rest_start_ate_m"] = ate(trajectory_of(same), rested.groundtruth).rmse_m
    after_rest = rested.imu_t_ns[0] + int(REST_S * NS_PER_S)
    row["rest_start_whole_ate_m"] = ate(trajectory_of(
        [o for o in rest_outputs if o.estimate.t_ns >= after_rest]), rested.groundtruth).rmse_m
    row["ate_ratio"] = row["ate_m"] / row["rest_start_ate_m"]
    return row


def cut(cfg: Config, sequence: str, offset_s: float, fitted: bool = False) -> dict:
    """The sequence cut ``offset_s`` in, against the whole sequence's run (seed 1);
    ``fitted``: flown from its ground truth's fitted motion with a synthesized IMU."""
    stereo = StereoParams() if cfg["cameras.count"] > 1 else None
    whole = euroc_recording(EUROC / sequence, cfg, TrackParams(), 1, stereo=stereo,
                            imu_from_groundtruth=fitted)
    cut_rec = euroc_recording(EUROC / sequence, cfg, TrackParams(), 1, start_offset_s=offset_s,
                              stereo=stereo, imu_from_groundtruth=fitted)
    whole_outputs = feed.run(Estimator(cfg), whole)
    estimator = Estimator(cfg)
    outputs = feed.run(estimator, cut_rec)
    row = {"sequence": sequence, "offset_s": offset_s}
    if estimator.init_info is None or not outputs:
        return row | {"init": None, "reason": estimator.reason}
    first = outputs[0].estimate.t_ns
    same = [o for o in whole_outputs if o.estimate.t_ns >= first]
    row |= {"init": estimator.init_info.mode_used,
            "time_to_init_s": (first - cut_rec.frames[0].t_ns) / NS_PER_S,
            "ate_m": ate(trajectory_of(outputs), cut_rec.groundtruth).rmse_m,
            "whole_run_ate_m": ate(trajectory_of(same), whole.groundtruth).rmse_m}
    row["ate_ratio"] = row["ate_m"] / row["whole_run_ate_m"]
    if cut_rec.groundtruth.velocities is not None:
        row["velocity_error"], row["gravity_error_deg"] = handover(outputs[0], cut_rec)
    return row


def _cut_job(job: tuple[Config, str, bool]) -> dict:
    cfg, spec, fitted = job
    sequence, offset = spec.rsplit(":", 1)
    return cut(cfg, sequence, float(offset), fitted)


def main_cuts(cfg: Config, cuts: list[str], out: Path, fitted: bool, workers: int) -> None:
    print("sequence offset | init  t_init | dv[m/s] tilt[deg] | ATE cut, whole run over the "
          "same interval, ratio")
    with ProcessPoolExecutor(workers) as pool:
        rows = list(pool.map(_cut_job, [(cfg, spec, fitted) for spec in cuts]))
    for row in rows:
        sequence, offset = row["sequence"], row["offset_s"]
        if row["init"] is None:
            print(f"{sequence} {offset:g} s | none: {row['reason']}")
            continue
        handed = (f"{row['velocity_error']:7.3f} {row['gravity_error_deg']:9.2f}"
                  if "velocity_error" in row else f"{'-':>7s} {'-':>9s}")
        print(f"{sequence} {offset:g} s | {row['init']:6s} {row['time_to_init_s']:5.2f} s | "
              f"{handed} | {row['ate_m']:.4f} m, {row['whole_run_ate_m']:.4f} m, "
              f"{row['ate_ratio']:.2f}")
    out.write_text(json.dumps({"backend": cfg["backend"], "fitted_motion": fitted,
                               "cuts": rows}, indent=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("init.json"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--speeds", type=float, nargs="+", default=[0.5, 1.0])
    parser.add_argument("--tracks", type=int, nargs="+", default=[30, 100])
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--backend", default="fixed_lag", choices=("isam2", "fixed_lag"))
    parser.add_argument("--cuts", nargs="+", metavar="SEQ:S",
                        help="real-IMU EuRoC sequences cut S s in (see above)")
    parser.add_argument("--fitted-motion", action="store_true",
                        help="with --cuts: fly the sequences from their ground truth's fitted "
                             "motion with a synthesized IMU (any of the eleven)")
    parser.add_argument("--workers", type=int, default=2, help="with --cuts: processes")
    parser.add_argument("--stereo", action="store_true",
                        help="stereo tracks (cam1 of the default configuration) and a "
                             "stereo configuration")
    args = parser.parse_args()
    cfg = Config({"backend": args.backend, "cameras.count": 2 if args.stereo else 1})
    if args.cuts:
        main_cuts(cfg, args.cuts, args.out, args.fitted_motion, args.workers)
        return
    rows = []
    print("speed tracks seed | init  t_init attempts ms/attempt | scale_sigma dv[m/s] "
          "tilt[deg] | ATE  rest-ATE ratio")
    for speed in args.speeds:
        for tracks in args.tracks:
            for seed in args.seeds:
                row = cell(cfg, speed, tracks, seed, args.duration)
                rows.append(row)
                if row["init"] is None:
                    print(f"{speed:5.2f} {tracks:6d} {seed:4d} | none: {row['reason']}")
                    continue
                print(f"{speed:5.2f} {tracks:6d} {seed:4d} | {row['init']:6s} "
                      f"{row['time_to_init_s']:5.2f} {row['attempts']:8d} "
                      f"{row['attempt_ms']:10.0f} | {row['scale_sigma']:11.3f} "
                      f"{row['velocity_error']:7.3f} {row['gravity_error_deg']:9.2f} | "
                      f"{row['ate_m']:.3f} {row['rest_start_ate_m']:.3f} "
                      f"{row['ate_ratio']:5.2f}", flush=True)
    args.out.write_text(json.dumps({"backend": args.backend, "duration_s": args.duration,
                                    "cells": rows}, indent=1))


if __name__ == "__main__":
    main()
