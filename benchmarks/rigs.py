"""ATE on rigs and rates nobody tuned to: camera and IMU rates, another camera, a noisier
IMU, more pixel noise, fewer tracks, each flown from rest and in motion.

    python benchmarks/rigs.py [--seeds 1 2 3] [--duration 30] [--backend fixed_lag isam2]
                              [--rigs base cam10 ...] [--starts rest moving slow]
                              [--workers 2] [--json out.json]

Every parameter of the estimator was chosen on EuRoC's rig (20 Hz images of a 752x480
camera looking sideways, a 200 Hz ADIS16448) and the generator's defaults. Each rig here
changes one thing, and its configuration says so, as a user's would: the estimator is
told the camera, the rates and the IMU noise it gets. Flights: the synthetic room
flight from a 3 s rest (``rest``), the same already in full motion (``moving``), and a
slow one in motion (``slow``: speed 0.4, rotation 0.5). Prints, per rig and start, the
ATE over the seeds (min, median, max, and "no start" for runs that never initialized) and
the median against the base rig's.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.eval.metrics import ate
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import CAMERA_RATE_HZ, synthetic_recording
from vio_backend.sim.features import TrackParams
from vio_backend.sim.trajectory import flight

# a forward-looking camera (optical axis along body x, image x along -y, image y along -z)
FORWARD_T_BC = [0.0, 0.0, 1.0, 0.05, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.02,
                0.0, 0.0, 0.0, 1.0]
# name: (overrides, camera rate [Hz], track parameters, what it is)
RIGS: dict[str, tuple[dict, float, dict, str]] = {
    "base": ({}, CAMERA_RATE_HZ, {}, "EuRoC's rig, as the defaults"),
    "cam10": ({}, 10.0, {}, "images at 10 Hz"),
    "cam30": ({}, 30.0, {}, "images at 30 Hz (tracks live 30 images, 1 s)"),
    "imu100": ({"imu.rate_hz": 100.0}, CAMERA_RATE_HZ, {}, "IMU at 100 Hz"),
    "imu400": ({"imu.rate_hz": 400.0}, CAMERA_RATE_HZ, {}, "IMU at 400 Hz"),
    "forward": ({"camera.T_BC": FORWARD_T_BC, "camera.intrinsics": [383.0, 383.0, 320.0, 240.0],
                 "camera.distortion_coefficients": [0.0, 0.0, 0.0, 0.0],
                 "camera.resolution": [640.0, 480.0]}, 30.0, {},
                "a 640x480 camera looking forward, 30 Hz, no distortion"),
    "wide": ({"camera.intrinsics": [250.0, 250.0, 376.0, 240.0],
              "camera.distortion_coefficients": [0.0, 0.0, 0.0, 0.0]}, CAMERA_RATE_HZ, {},
             "a wide lens (focal 250 px)"),
    "noisy-imu": ({"imu.gyroscope_noise_density": 1.7e-3,
                   "imu.accelerometer_noise_density": 1.0e-2,
                   "imu.gyroscope_random_walk": 1.0e-4,
                   "imu.accelerometer_random_walk": 1.0e-2}, CAMERA_RATE_HZ, {},
                  "gyro noise 10x, accelerometer 5x, random walks 5x and 3.3x EuRoC's"),
    "px2": ({"camera.pixel_sigma": 2.0}, CAMERA_RATE_HZ, {"pixel_noise": 2.0},
            "2 px feature noise"),
    "tracks30": ({}, CAMERA_RATE_HZ, {"target_per_frame": 30}, "30 tracks per image"),
    "tracks20": ({}, CAMERA_RATE_HZ, {"target_per_frame": 20}, "20 tracks per image"),
}
STARTS = {"rest": flight(), "moving": flight(1.0, 1.0, moving_start=True),
          "slow": flight(0.4, 0.5, moving_start=True)}


def run_one(job: tuple[str, str, str, int, float]) -> float | None:
    """ATE [m] of one flight, or None when the estimator never started."""
    rig, start, backend, seed, duration = job
    overrides, camera_hz, tracks, _ = RIGS[rig]
    cfg = Config({**overrides, "backend": backend})
    recording = synthetic_recording(cfg, TrackParams(**tracks), seed, duration_s=duration,
                                    spec=STARTS[start], camera_rate_hz=camera_hz)
    outputs = feed.run(Estimator(cfg), recording)
    if not outputs:
        return None
    return ate(trajectory_of(outputs), recording.groundtruth).rmse_m


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--backend", nargs="+", default=["fixed_lag", "isam2"])
    parser.add_argument("--rigs", nargs="+", choices=sorted(RIGS), default=list(RIGS))
    parser.add_argument("--starts", nargs="+", choices=sorted(STARTS), default=list(STARTS))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json")
    args = parser.parse_args()
    rigs = ["base"] + [r for r in args.rigs if r != "base"]
    cells = [(rig, start, backend) for backend in args.backend for start in args.starts
             for rig in rigs]
    jobs = [(rig, start, backend, seed, args.duration) for rig, start, backend in cells
            for seed in args.seeds]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(run_one, jobs))
    n = len(args.seeds)
    table = {cell: results[i * n:(i + 1) * n] for i, cell in enumerate(cells)}
    print("| backend | start | rig | ATE min – median – max [m] | median / base |")
    print("|---|---|---|---|---|")
    summary = []
    for (rig, start, backend), ates in table.items():
        started = [a for a in ates if a is not None]
        base = [a for a in table[("base", start, backend)] if a is not None]
        median = statistics.median(started) if started else None
        ratio = median / statistics.median(base) if median is not None and base else None
        text = (f"{min(started):.3f} – {median:.3f} – {max(started):.3f}" if started else "")
        if len(started) < n:
            text += f" ({n - len(started)} of {n}: no start)"
        print(f"| {backend} | {start} | {rig} | {text} | "
              f"{'' if ratio is None else f'{ratio:.2f}'} |")
        summary.append({"backend": backend, "start": start, "rig": rig,
                        "description": RIGS[rig][3], "ate_m": ates})
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
