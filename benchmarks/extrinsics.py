"""The camera's pose on the rig as the estimator is told it (``camera.T_BC``) against the
one the images were made with: the ATE of flights run with an extrinsic that is off by a
rotation or a translation, against the same flight run with the true one.

    python benchmarks/extrinsics.py [--seeds 1 2 3] [--euroc-seeds 1]
                                    [--rotations-deg 0.5 1 2] [--translations-cm 1 2 5]
                                    [--backend fixed_lag] [--workers 2] [--json out.json]
    python benchmarks/extrinsics.py --check

``--check`` shows instead what the estimator's check of the rotation
(``core/extrinsic_check.py``) says, with the true extrinsic, with it 1° and 3° off, and
inverted (T_CB given for T_BC), on a synthetic flight and on 30 s of the real-IMU MH_01
(from 50 s), V1_01 (from 20 s) and V1_02 (from 5 s) flights: the share of the turns left
unexplained, when it judged, and the keyframes of the run.

Flights: synthetic room flights of 30 s, and 60 s of the real-IMU MH_01 sequence from
20 s in (shared/data, synthesized tracks). The rotation error turns the camera about a
horizontal axis of the body, (1, 1, 0)/√2; the translation error moves it along
(1, −1, 1)/√3. Kalibr's calibrations are good to about 0.1° and a few millimetres; a
camera measured by hand is often a degree and a centimetre or two off.
"""
from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.core.geometry import so3_exp
from vio_backend.eval.metrics import ate
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import euroc_recording, synthetic_recording
from vio_backend.sim.features import TrackParams

from flights import EUROC, ratio_row, recording_of, write_results

ROTATION_AXIS = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
TRANSLATION_AXIS = np.array([1.0, -1.0, 1.0]) / np.sqrt(3.0)


def told(rotation_deg: float, translation_cm: float) -> list[float]:
    """``camera.T_BC`` off the true one by that rotation and translation."""
    T = Config().T_BC.copy()
    T[:3, :3] = so3_exp(ROTATION_AXIS * np.radians(rotation_deg)) @ T[:3, :3]
    T[:3, 3] += TRANSLATION_AXIS * translation_cm / 100.0
    return T.ravel().tolist()


def run_one(job: tuple[str, int, float, float, str]) -> float | None:
    """ATE [m] of one flight with the extrinsic off by ``rotation_deg`` and
    ``translation_cm``."""
    kind, seed, rotation_deg, translation_cm, backend = job
    recording = recording_of(kind, seed)
    estimator = Estimator(Config({"backend": backend,
                                  "camera.T_BC": told(rotation_deg, translation_cm)}))
    outputs = feed.run(estimator, recording)
    if not outputs:
        return None
    return ate(trajectory_of(outputs), recording.groundtruth).rmse_m


CHECK_FLIGHTS = (("synthetic", 0.0), ("MH_01_easy", 50.0), ("V1_01_easy", 20.0),
                 ("V1_02_medium", 5.0))


def check_one(job: tuple[str, float, str]) -> tuple[float | None, float | None, int]:
    """(unexplained share, seconds from the first IMU sample to the verdict, keyframes)."""
    kind, start_s, variant = job
    if kind == "synthetic":
        recording = synthetic_recording(Config(), TrackParams(), 1, duration_s=30.0)
    else:
        recording = euroc_recording(EUROC / kind, Config(), TrackParams(), seed=1,
                                    start_offset_s=start_s, duration_s=30.0)
    T = (np.linalg.inv(Config().T_BC).ravel().tolist() if variant == "inverted"
         else told(float(variant), 0.0))
    estimator = Estimator(Config({"camera.T_BC": T}))
    keyframes, judged = 0, None
    for event in feed.events(recording):
        is_imu = hasattr(event, "gyro")
        keyframes += len(estimator.add_imu(event) if is_imu else estimator.add_features(event))
        if judged is None and estimator.extrinsic_check.verdict is not None:
            judged = (event.t_ns - int(recording.imu_t_ns[0])) * 1e-9
    verdict = estimator.extrinsic_check.verdict
    return (verdict.unexplained if verdict else None), judged, keyframes


def main_check(workers: int) -> int:
    jobs = [(kind, start, variant) for kind, start in CHECK_FLIGHTS
            for variant in ("0", "1", "3", "inverted")]
    with ProcessPoolExecutor(workers) as pool:
        results = dict(zip(jobs, pool.map(check_one, jobs)))
    print("| flight | camera.T_BC | unexplained | judged at | keyframes in 30 s |")
    print("|---|---|---|---|---|")
    for (kind, start, variant), (share, judged, keyframes) in results.items():
        told_as = {"0": "true", "inverted": "inverted"}.get(variant, f"{variant}° off")
        print(f"| {kind} from {start:g} s | {told_as} | "
              f"{'no verdict' if share is None else f'{share:.3f}'} | "
              f"{'' if judged is None else f'{judged:.1f} s'} | {keyframes} |")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--euroc-seeds", type=int, nargs="*", default=[1])
    parser.add_argument("--rotations-deg", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    parser.add_argument("--translations-cm", type=float, nargs="+", default=[1.0, 2.0, 5.0])
    parser.add_argument("--backend", default="fixed_lag", choices=("fixed_lag", "isam2"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json")
    parser.add_argument("--check", action="store_true",
                        help="what the check of the rotation says (see above)")
    args = parser.parse_args()
    if args.check:
        return main_check(args.workers)
    flights = [("synthetic", s) for s in args.seeds]
    flights += [("MH_01_easy", s) for s in args.euroc_seeds]
    errors = [(0.0, 0.0)] + [(r, 0.0) for r in args.rotations_deg] + [
        (0.0, t) for t in args.translations_cm]
    jobs = [(kind, seed, r, t, args.backend) for kind, seed in flights for r, t in errors]
    with ProcessPoolExecutor(args.workers) as pool:
        results = dict(zip(jobs, pool.map(run_one, jobs)))
    print("| flights | extrinsic error | ATE min – max [m] | × true extrinsic: min – median – max |")
    print("|---|---|---|---|")
    for kind in dict.fromkeys(kind for kind, _ in flights):
        for r, t in errors:
            runs = [(job, a) for job, a in results.items()
                    if job[0] == kind and job[2] == r and job[3] == t]
            label = "none" if r == t == 0 else (f"{r:g}°" if r else f"{t:g} cm")
            print(ratio_row(kind, label, [a for _, a in runs],
                            [results[(job[0], job[1], 0.0, 0.0, args.backend)]
                             for job, _ in runs]))
    if args.json:
        write_results(args.json, results,
                      ("flight", "seed", "rotation_deg", "translation_cm", "backend"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
