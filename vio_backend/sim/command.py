"""The ``vio-backend simulate`` subcommand: write an EuRoC-style bag (DESIGN §4, §5).

``add_arguments`` fills an argparse (sub)parser and ``run`` executes it, so the package's
command line only has to wire them in. Bad input ends with exit code 2 (the command line's
"nothing could be done") and a one-line reason on stderr; a half-written bag is removed.

``--fault`` (repeatable) damages the bag on purpose, for robustness tests (``faults.py``);
what was done is recorded in ``faults.json`` inside the bag directory.

``--stereo`` adds cam1 (the configuration's ``camera1.*``) as a VINS-Fusion stereo front-end
would: the cam0 tracks matched into cam1, the same id with ``camera_id`` 1 in the same
message (``features.py``; for ``--from-bag``, ``stereo.py``). The cam0 rows stay those of
the monocular bag of the same seed.
"""
from __future__ import annotations

import argparse
import shutil
from dataclasses import replace
import sys
from pathlib import Path

import numpy as np

from ..core.config import Config, ConfigError, load_config
from ..io.bag import BagError
from ..io.messages import RosbagsTypes
from .bag_maker import (CAMERA_RATE_HZ, STEREO_TOPICS, TOPICS, Recording, StreamMessage,
                        bag_stream, euroc_recording, recording_messages, stereo_rng,
                        synthetic_recording, write_stream)
from .faults import (FaultContext, FaultSpec, apply_file_faults, apply_stream_faults,
                     describe_faults, parse_fault, write_fault_record)
from .features import StereoParams, TrackParams
from .imu import DEFAULT_ACC_BIAS, DEFAULT_GYRO_BIAS
from .stereo import Cam1Summary, add_cam1_to_stream
from .trajectory import MotionSpec, flight

PROG = "vio-backend simulate"
EXIT_UNUSABLE = 2
DEFAULT_UNMATCHED = 0.1
MIN_BASELINE_M = 1e-3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the simulate options to ``parser``."""
    parser.add_argument("out", metavar="OUT", type=Path, help="bag directory to create")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--euroc", metavar="FOLDER", type=Path,
                        help="EuRoC ASL sequence folder: real IMU and ground truth, "
                             "synthesized feature tracks")
    source.add_argument("--synthetic", action="store_true",
                        help="fully synthetic room-scale trajectory")
    source.add_argument("--from-bag", metavar="BAG", type=Path,
                        help="an existing EuRoC-style bag, cut and rewritten (with --fault)")
    parser.add_argument("--seed", type=int, default=0,
                        help="random seed of the recording and the faults (default 0)")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="length [s] (default: synthetic 60, EuRoC and bag to the end)")
    parser.add_argument("--start-offset", type=float, default=0.0, metavar="S",
                        help="EuRoC: start this long after the first ground-truth pose; "
                             "bag: after its first message [s]")
    parser.add_argument("--fault", action="append", default=[], type=_fault_argument,
                        metavar="NAME[:k=v,...]",
                        help="damage the bag on purpose (repeatable; times in s from the "
                             "first message): " + describe_faults())
    parser.add_argument("--features-per-frame", type=int, default=120, metavar="N",
                        help="synthetic, EuRoC: tracks per image (default 120)")
    parser.add_argument("--outlier-fraction", type=float, default=0.0, metavar="F",
                        help="synthetic, EuRoC: fraction of measurements replaced by a random "
                             "pixel (default 0)")
    parser.add_argument("--track-lifetime", type=float, default=30.0, metavar="FRAMES",
                        help="synthetic, EuRoC: mean track lifetime in images before random "
                             "loss (default 30)")
    parser.add_argument("--camera-rate", type=float, metavar="HZ",
                        help=f"synthetic: image rate [Hz] (default {CAMERA_RATE_HZ:g}; the IMU's "
                             "is imu.rate_hz of --config)")
    parser.add_argument("--pixel-noise", type=float, default=1.0, metavar="PX",
                        help="synthetic, EuRoC: measurement noise sigma [px] (default 1)")
    parser.add_argument("--stereo", action="store_true",
                        help="also cam1 (camera1.* of the configuration): every cam0 track "
                             "that cam1 sees is reported again with the same id and "
                             "camera_id 1, with noise and outliers of its own (--pixel-noise, "
                             "--outlier-fraction; with --from-bag they apply to cam1 only)")
    parser.add_argument("--stereo-unmatched", type=float, metavar="F",
                        help=f"with --stereo: fraction of the features visible in cam1 whose "
                             f"left-right match fails in an image (no cam1 row; default "
                             f"{DEFAULT_UNMATCHED:g})")
    parser.add_argument("--imu-from-groundtruth", action="store_true",
                        help="EuRoC: synthesize the IMU (noise and biases as --synthetic) "
                             "from the recorded flight's motion, fitted to its ground truth, "
                             "instead of reading imu0 (for sequences that have none)")
    parser.add_argument("--groundtruth", type=Path, metavar="FILE",
                        help="EuRoC: another truth of the flight (TUM, EuRoC or vicon2gt "
                             "file) to synthesize the tracks from and to write, instead of "
                             "state_groundtruth_estimate0 (V1_01's vicon2gt re-estimate)")
    parser.add_argument("--imu-noise", action=argparse.BooleanOptionalAction, default=True,
                        help="synthetic: IMU white noise and bias random walk (default on)")
    parser.add_argument("--gyro-bias", type=float, nargs=3, default=DEFAULT_GYRO_BIAS,
                        metavar=("X", "Y", "Z"), help="synthetic: initial gyro bias [rad/s]")
    parser.add_argument("--acc-bias", type=float, nargs=3, default=DEFAULT_ACC_BIAS,
                        metavar=("X", "Y", "Z"), help="synthetic: initial accelerometer bias "
                                                      "[m/s^2]")
    parser.add_argument("--static-start", type=float, default=MotionSpec().static_s,
                        metavar="S", help="synthetic: rest at the start [s] (default 3)")
    parser.add_argument("--moving-start", action="store_true",
                        help="synthetic: already in full motion at the first sample (no "
                             "rest, no ramp; --static-start 0 ramps up from rest instead)")
    parser.add_argument("--speed-scale", type=float, default=1.0, metavar="F",
                        help="synthetic: scale the flight's positions, so its speeds and "
                             "accelerations (1 flies at up to about 1.5 m/s; default 1)")
    parser.add_argument("--rotation-scale", type=float, default=1.0, metavar="F",
                        help="synthetic: scale its yaw, pitch and roll swings (1 turns at "
                             "up to about 1.1 rad/s, 0.2 gently; default 1)")
    parser.add_argument("--corridor", type=float, metavar="M_PER_S",
                        help="synthetic: cruise down a corridor along world x at this "
                             "constant speed, on top of the flight (make its swings small "
                             "with --speed-scale and --rotation-scale: 0.05 and 0.1 give "
                             "a straight, steady corridor flight)")
    parser.add_argument("--rest", type=float, nargs=2, metavar=("START", "DURATION"),
                        help="synthetic: also rest for DURATION s from START s")
    parser.add_argument("--config", type=Path, metavar="FILE",
                        help="parameter file with the calibration (default: config/euroc.yaml)")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                        help="rosbag2 storage (default mcap)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace OUT if it is an existing bag")


def _fault_argument(text: str) -> FaultSpec:
    try:
        return parse_fault(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _stereo(args: argparse.Namespace, cfg: Config) -> StereoParams | None:
    """The stereo matching asked for, or None without --stereo."""
    if not args.stereo:
        if args.stereo_unmatched is not None:
            raise ValueError("--stereo-unmatched needs --stereo")
        return None
    baseline = np.linalg.norm(cfg.camera_T_BC(1)[:3, 3] - cfg.T_BC[:3, 3])
    if baseline < MIN_BASELINE_M:
        raise ValueError(f"--stereo: camera1.T_BC puts cam1 {baseline * 1e3:.2g} mm from cam0; "
                         "a stereo rig needs a baseline")
    return StereoParams(DEFAULT_UNMATCHED if args.stereo_unmatched is None
                        else args.stereo_unmatched)


def _record(args: argparse.Namespace, cfg: object, params: TrackParams,
            stereo: StereoParams | None) -> Recording:
    if args.euroc is not None:
        return euroc_recording(args.euroc, cfg, params, args.seed, args.start_offset,
                               args.duration, stereo=stereo,
                               imu_from_groundtruth=args.imu_from_groundtruth,
                               groundtruth=args.groundtruth)
    if args.imu_from_groundtruth:
        raise ValueError("--imu-from-groundtruth needs --euroc")
    if args.moving_start and args.static_start != MotionSpec().static_s:
        raise ValueError("--moving-start and --static-start exclude each other")
    if args.speed_scale <= 0 or args.rotation_scale < 0:
        raise ValueError("--speed-scale must be > 0 and --rotation-scale >= 0")
    if args.corridor is not None and not args.corridor > 0:
        raise ValueError(f"--corridor must be > 0 m/s, got {args.corridor}")
    spec = replace(flight(args.speed_scale, args.rotation_scale, args.moving_start,
                          args.static_start),
                   rest=None if args.rest is None else (args.rest[0], args.rest[1]),
                   cruise=(args.corridor or 0.0, 0.0, 0.0))
    return synthetic_recording(cfg, params, args.seed,
                               60.0 if args.duration is None else args.duration, spec,
                               args.imu_noise, tuple(args.gyro_bias), tuple(args.acc_bias),
                               stereo=stereo,
                               camera_rate_hz=CAMERA_RATE_HZ if args.camera_rate is None
                               else args.camera_rate)


def _prepare_output(out: Path, overwrite: bool) -> None:
    if not out.exists():
        return
    if not overwrite:
        raise ValueError(f"{out} exists; pass --overwrite to replace it")
    if not (out / "metadata.yaml").is_file():
        raise ValueError(f"{out} exists and is not a bag; not replacing it")
    shutil.rmtree(out)


def _source(args: argparse.Namespace, cfg: Config
            ) -> tuple[dict[str, str], list[StreamMessage], Recording | Cam1Summary | None]:
    """Topics and messages of the requested source (and the recording behind them, or for
    a bag given cam1 rows what was added)."""
    if args.groundtruth is not None and args.euroc is None:
        raise ValueError("--groundtruth needs --euroc")
    if args.camera_rate is not None and not args.synthetic:
        raise ValueError("--camera-rate needs --synthetic (EuRoC images and a bag's keep "
                         "their stamps)")
    stereo = _stereo(args, cfg)
    if args.from_bag is not None:
        topics, stream = bag_stream(args.from_bag, args.start_offset, args.duration)
        if stereo is None:
            return topics, stream, None
        params = TrackParams(pixel_noise=args.pixel_noise,
                             outlier_fraction=args.outlier_fraction)
        return add_cam1_to_stream(topics, stream, cfg, params, stereo, stereo_rng(args.seed),
                                  RosbagsTypes())
    params = TrackParams(args.features_per_frame, args.track_lifetime, args.pixel_noise,
                         args.outlier_fraction)
    recording = _record(args, cfg, params, stereo)
    topics = STEREO_TOPICS if recording.stereo else TOPICS
    return dict(topics), recording_messages(recording, cfg, RosbagsTypes()), recording


def _summary(args: argparse.Namespace, stream: list[StreamMessage], counts: dict[str, int],
             source: Recording | Cam1Summary | None, faults: list[FaultSpec]) -> str:
    size_mb = sum(p.stat().st_size for p in args.out.rglob("*") if p.is_file()) / 1e6
    duration = (stream[-1].log_ns - stream[0].log_ns) / 1e9 if stream else 0.0
    imu = f"{counts.get('/imu0', 0)} IMU" + (
        " (synthesized from the ground truth's motion)" if args.imu_from_groundtruth else "")
    text = f"wrote {args.out}: {duration:.1f} s, {imu}, "
    if isinstance(source, Recording):
        cam0 = [f.of_camera(0) for f in source.frames]
        tracks = np.array([len(f) for f in cam0])
        outliers = sum(int(f.outlier.sum()) for f in cam0)
        text += (f"{counts['/cam0/features']} feature frames "
                 f"({tracks.mean() if len(tracks) else 0:.1f} tracks/frame, "
                 f"{outliers / max(int(tracks.sum()), 1):.1%} outliers), ")
        if source.stereo:
            cam1 = [f.of_camera(1) for f in source.frames]
            rows = np.array([len(f) for f in cam1])
            text += (f"cam1 {rows.mean() if len(rows) else 0:.1f} rows/frame "
                     f"({int(rows.sum()) / max(int(tracks.sum()), 1):.1%} of the tracks), ")
    else:
        text += f"{counts.get('/cam0/features', 0)} feature frames, "
        if isinstance(source, Cam1Summary):
            text += (f"cam1 {source.rows} rows ({source.tracks} of {source.of} tracks "
                     "triangulated), ")
            if source.left_alone:
                text += (f"{source.left_alone} feature frames left as they were "
                         "(malformed or without a camera_id layout), ")
    text += f"{counts.get('/groundtruth', 0)} ground-truth poses, {size_mb:.1f} MB"
    if faults:
        text += f"; faults: {', '.join(f.name for f in faults)}"
    return text


def run(args: argparse.Namespace) -> int:
    """Write the bag; print a one-line summary. Returns the exit code."""
    try:
        cfg = load_config(args.config)
        if args.duration is not None and args.duration <= 0:
            raise ValueError(f"--duration must be > 0, got {args.duration}")
        _prepare_output(args.out, args.overwrite)
        topics, stream, source = _source(args, cfg)
        context = FaultContext.from_config(RosbagsTypes(), cfg, stream[0].log_ns)
        stream, records = apply_stream_faults(stream, args.fault, context, args.seed)
    except (ValueError, ConfigError, BagError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_UNUSABLE
    try:
        counts = write_stream(args.out, stream, topics, args.storage)
        records += apply_file_faults(args.out, args.fault)
        if args.fault:
            write_fault_record(args.out, args.seed, context.t0_ns, records)
    except (BagError, OSError, ValueError) as exc:
        shutil.rmtree(args.out, ignore_errors=True)
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_UNUSABLE
    print(_summary(args, stream, counts, source, args.fault))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m vio_backend.sim.command``)."""
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
