"""Compose EuRoC-style recordings (DESIGN §4) and write them as bags.

Three sources: an EuRoC ASL folder (real IMU and ground truth, synthesized feature tracks
on a landmark hall around the flown trajectory), a synthetic trajectory (everything
synthesized, exactly consistent), or an existing EuRoC-style bag (:func:`bag_stream`, a
cut of it, to be rewritten with faults). The first two become a :class:`Recording`, whose
messages (:func:`recording_messages`) :func:`write_stream` turns into a rosbag2 with

- ``/imu0`` sensor_msgs/Imu (frame ``imu0``), ``/cam0/features`` sensor_msgs/PointCloud and
  ``/cam0/camera_info`` (frame ``cam0``) at every image,
- ``/tf_static`` (imu0 -> cam0 = T_BC) once at the start, latched,
- ``/groundtruth`` geometry_msgs/PoseStamped (body pose in ``world``) at the GT rate.

With stereo (a :class:`StereoParams`), cam1's rows join cam0's in the same
``/cam0/features`` message (``camera_id`` 1, VINS-Fusion), ``/cam1/camera_info`` (frame
``cam1``) follows ``/cam0/camera_info`` and ``/tf_static`` also holds imu0 -> cam1.

Randomness comes from one seed, split into independent streams for the landmarks, the
tracks, the IMU noise and cam1's matches, so changing one option does not reshuffle the
others (and a stereo recording's cam0 rows are those of the monocular one).
"""
from __future__ import annotations

import dataclasses
import heapq
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, NamedTuple

import numpy as np

from ..core.camera import CameraModel
from ..core.geometry import rot_to_quat
from ..core.types import ImuSample
from ..io import euroc
from ..io import messages as msgs
from ..io.bag import BagError, BagWriter, bag_summary, read_logged
from ..io.groundtruth import Trajectory, read_trajectory
from .features import StereoParams, SyntheticFrame, TrackParams, add_cam1, synthesize_tracks
from .imu import DEFAULT_ACC_BIAS, DEFAULT_GYRO_BIAS, ImuNoise, synthesize_imu
from .landmarks import corridor_landmarks, room_landmarks, surrounding_landmarks
from .recorded_motion import RecordedMotion
from .trajectory import NS_PER_S, MotionSpec, SyntheticTrajectory, regular_stamps

CAMERA_RATE_HZ = 20.0
TOPICS = {
    "/imu0": "sensor_msgs/msg/Imu",
    "/cam0/features": "sensor_msgs/msg/PointCloud",
    "/cam0/camera_info": "sensor_msgs/msg/CameraInfo",
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/groundtruth": "geometry_msgs/msg/PoseStamped",
}
CAM1_INFO = "/cam1/camera_info"


def with_cam1_info(topics: Mapping[str, str]) -> dict[str, str]:
    """``topics`` with cam1's camera_info right after cam0's (the order a bag declares
    them in), when cam0's is there."""
    out: dict[str, str] = {}
    for name, msgtype in topics.items():
        out[name] = msgtype
        if name == "/cam0/camera_info":
            out[CAM1_INFO] = msgtype
    return out


STEREO_TOPICS = with_cam1_info(TOPICS)  # the topics of a stereo bag


@dataclass(frozen=True)
class Recording:
    """Everything a bag will hold: IMU samples, ground truth, the feature frames, and the
    landmark map behind them (kept for tests and diagnostics, not written)."""

    imu_t_ns: np.ndarray
    imu_gyro: np.ndarray
    imu_acc: np.ndarray
    groundtruth: Trajectory
    frames: list[SyntheticFrame]
    landmarks: np.ndarray
    stereo: bool = False

    @property
    def duration_s(self) -> float:
        return float(self.imu_t_ns[-1] - self.imu_t_ns[0]) / NS_PER_S


def _streams(seed: int) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator,
                                  np.random.Generator]:
    """Landmarks, tracks, IMU noise and cam1's matches. A SeedSequence's children depend on
    their index only, so the fourth (stereo) leaves the first three as they were."""
    landmarks, tracks, imu, stereo = np.random.SeedSequence(seed).spawn(4)
    return (np.random.default_rng(landmarks), np.random.default_rng(tracks),
            np.random.default_rng(imu), np.random.default_rng(stereo))


def stereo_rng(seed: int) -> np.random.Generator:
    """The random stream of cam1's matches for ``seed`` (the one a recording uses)."""
    return _streams(seed)[3]


def _with_cam1(frames: list[SyntheticFrame], landmarks: np.ndarray, R_WB: np.ndarray,
               p_WB: np.ndarray, cfg: Any, params: TrackParams, stereo: StereoParams | None,
               rng: np.random.Generator) -> list[SyntheticFrame]:
    if stereo is None:
        return frames
    return list(add_cam1(frames, landmarks, R_WB, p_WB, CameraModel.from_config(cfg, camera=1),
                         cfg.camera_T_BC(1), params, stereo, rng))


def euroc_recording(folder: str | Path, cfg: Any, params: TrackParams, seed: int,
                    start_offset_s: float = 0.0, duration_s: float | None = None,
                    landmark_density_per_m2: float = 6.0, *,
                    stereo: StereoParams | None = None,
                    imu_from_groundtruth: bool = False,
                    groundtruth: str | Path | None = None) -> Recording:
    """Real IMU and ground truth of an EuRoC sequence, with synthesized tracks.

    The segment starts ``start_offset_s`` after the first ground-truth pose and lasts
    ``duration_s`` (default: to the end), cut to the span where both IMU and ground truth
    exist. Image stamps come from cam0/data.csv, or a 20 Hz grid without it. With
    ``stereo``, cam1 (the configuration's ``camera1.*``) sees the same landmarks.
    ``imu_from_groundtruth``: the recorded flight's motion, fitted (``RecordedMotion``),
    with an IMU synthesized from it as for a synthetic flight (noise and biases as
    ``synthetic_recording``'s), for sequences that come without imu0 data; the ground
    truth is then the fit, whose span leaves out the recording's first and last 0.5 s
    (``start_offset_s`` counts from the fit's first pose). ``groundtruth``: another truth
    of the same flight (a TUM, EuRoC or vicon2gt file) to make the tracks from and to
    write, instead of the sequence's ``state_groundtruth_estimate0``.
    """
    gt = (read_trajectory(groundtruth) if groundtruth is not None
          else euroc.read_groundtruth(folder))
    if imu_from_groundtruth:
        gt, t_imu, gyro, acc = _imu_from_motion(gt, cfg, seed)
    else:
        if not (euroc.mav0(folder) / "imu0" / "data.csv").is_file():
            raise ValueError(f"{folder}: no imu0/data.csv (ground truth only); synthesize the "
                             f"IMU from the recorded motion instead (--imu-from-groundtruth)")
        t_imu, gyro, acc = euroc.read_imu(folder)
    lo, hi = max(t_imu[0], gt.t_ns[0]), min(t_imu[-1], gt.t_ns[-1])
    if lo >= hi:
        raise ValueError(f"{folder}: IMU and ground truth do not overlap in time")
    start = max(int(gt.t_ns[0]) + round(start_offset_s * NS_PER_S), int(lo))
    end = int(hi) if duration_s is None else min(start + round(duration_s * NS_PER_S), int(hi))
    if end - start < NS_PER_S:
        raise ValueError(f"{folder}: less than 1 s of IMU and ground truth after the start "
                         f"offset ({(hi - lo) / NS_PER_S:.1f} s overlap in all)")
    keep = (t_imu >= start) & (t_imu <= end)
    segment = gt.between(start, end)
    stamps = euroc.read_camera_stamps(folder)
    if stamps is None:
        stamps = regular_stamps(start, end, CAMERA_RATE_HZ)
    stamps = stamps[(stamps >= segment.t_ns[0]) & (stamps <= segment.t_ns[-1])]
    poses = segment.interpolate(stamps)

    rng_landmarks, rng_tracks, _, rng_stereo = _streams(seed)
    landmarks = surrounding_landmarks(segment.positions, rng_landmarks,
                                      density_per_m2=landmark_density_per_m2)
    R_WB = poses.rotations()
    frames = list(synthesize_tracks(landmarks, stamps, R_WB, poses.positions,
                                    CameraModel.from_config(cfg), cfg.T_BC, params, rng_tracks))
    frames = _with_cam1(frames, landmarks, R_WB, poses.positions, cfg, params, stereo,
                        rng_stereo)
    return Recording(t_imu[keep], gyro[keep], acc[keep], segment, frames, landmarks,
                     stereo is not None)


def _imu_from_motion(gt: Trajectory, cfg: Any, seed: int
                     ) -> tuple[Trajectory, np.ndarray, np.ndarray, np.ndarray]:
    """The fitted motion of ``gt`` as ground truth at the IMU rate (with velocity and the
    true biases), and the IMU synthesized from it: stamps, gyro, acc."""
    motion = RecordedMotion.fit(gt)
    _, _, rng_imu, _ = _streams(seed)
    imu = synthesize_imu(motion, regular_stamps(motion.t0_ns, motion.t_end_ns,
                                                cfg["imu.rate_hz"]),
                         ImuNoise.from_config(cfg), rng_imu, DEFAULT_GYRO_BIAS,
                         DEFAULT_ACC_BIAS, cfg["imu.gravity"])
    fitted = motion.poses(imu.t_ns)
    truth = Trajectory(imu.t_ns, fitted.positions, fitted.quats_xyzw, fitted.velocities,
                       imu.bias_gyro, imu.bias_acc)
    return truth, imu.t_ns, imu.gyro, imu.acc


def synthetic_recording(cfg: Any, params: TrackParams, seed: int, duration_s: float = 60.0,
                        spec: MotionSpec = MotionSpec(), imu_noise: bool = True,
                        gyro_bias: tuple[float, float, float] = DEFAULT_GYRO_BIAS,
                        acc_bias: tuple[float, float, float] = DEFAULT_ACC_BIAS,
                        landmark_density_per_m2: float = 8.0, *,
                        stereo: StereoParams | None = None,
                        camera_rate_hz: float = CAMERA_RATE_HZ) -> Recording:
    """A fully synthetic recording in a 10 m x 10 m x 4 m room (with a cruise, a 3 m wide
    corridor along its path: ``corridor_landmarks``). The ground truth (at the
    IMU rate) also carries the true velocity and biases. With ``stereo``, cam1 (the
    configuration's ``camera1.*``) sees the same landmarks."""
    if duration_s <= 0:
        raise ValueError(f"duration must be > 0 s, got {duration_s}")
    if not 0 < camera_rate_hz <= cfg["imu.rate_hz"]:
        raise ValueError(f"camera rate must be > 0 Hz and at most the IMU's "
                         f"({cfg['imu.rate_hz']:g} Hz), got {camera_rate_hz:g}")
    trajectory = SyntheticTrajectory(spec)
    t0 = trajectory.t0_ns
    t_end = t0 + round(duration_s * NS_PER_S)
    rng_landmarks, rng_tracks, rng_imu, rng_stereo = _streams(seed)
    noise = ImuNoise.from_config(cfg) if imu_noise else ImuNoise.none()
    imu = synthesize_imu(trajectory, regular_stamps(t0, t_end, cfg["imu.rate_hz"]), noise,
                         rng_imu, gyro_bias, acc_bias, cfg["imu.gravity"])
    truth = trajectory.at(imu.t_ns)
    quats = np.array([rot_to_quat(R) for R in truth.R_WB])
    gt = Trajectory(imu.t_ns, truth.p_W, quats, truth.v_W, imu.bias_gyro, imu.bias_acc)

    stamps = regular_stamps(t0, t_end, camera_rate_hz)
    at_images = trajectory.at(stamps)
    if any(spec.cruise):  # a cruise leaves any room: a corridor along its path
        landmarks = corridor_landmarks(truth.p_W, rng_landmarks, landmark_density_per_m2)
    else:
        landmarks = room_landmarks(rng_landmarks, density_per_m2=landmark_density_per_m2)
    frames = list(synthesize_tracks(landmarks, stamps, at_images.R_WB, at_images.p_W,
                                    CameraModel.from_config(cfg), cfg.T_BC, params, rng_tracks))
    frames = _with_cam1(frames, landmarks, at_images.R_WB, at_images.p_W, cfg, params, stereo,
                        rng_stereo)
    return Recording(imu.t_ns, imu.gyro, imu.acc, gt, frames, landmarks, stereo is not None)


class StreamMessage(NamedTuple):
    """One message of a bag being composed: its topic, log (write) time and the message.

    A stream is a list of these in log-time order; faults (``faults.py``) transform it
    before it is written."""

    topic: str
    log_ns: int
    msg: Any


def recording_messages(recording: Recording, cfg: Any,
                       types: msgs.MessageTypes) -> list[StreamMessage]:
    """Every message of the recording in log-time order (log time = stamp): /tf_static
    first, then the timed topics merged (an image after the IMU sample of its stamp)."""
    camera = CameraModel.from_config(cfg)
    camera1 = CameraModel.from_config(cfg, camera=1) if recording.stereo else None

    def imu() -> Iterator[tuple[int, int, str, Any]]:
        for t, g, a in zip(recording.imu_t_ns, recording.imu_gyro, recording.imu_acc):
            yield int(t), 0, "/imu0", msgs.imu_to_msg(types, ImuSample(int(t), acc=a, gyro=g))

    def images() -> Iterator[tuple[int, int, str, Any]]:
        for frame in recording.frames:
            yield frame.t_ns, 1, "/cam0/camera_info", msgs.camera_info_msg(types, camera,
                                                                          frame.t_ns)
            if camera1 is not None:
                yield frame.t_ns, 1, CAM1_INFO, msgs.camera_info_msg(types, camera1, frame.t_ns,
                                                                     frame_id="cam1")
            yield frame.t_ns, 2, "/cam0/features", msgs.features_to_msg(
                types, frame.to_feature_frame(), uv=frame.uv, velocities=frame.velocity)

    def groundtruth() -> Iterator[tuple[int, int, str, Any]]:
        gt = recording.groundtruth
        for t, p, q in zip(gt.t_ns, gt.positions, gt.quats_xyzw):
            yield int(t), 3, "/groundtruth", msgs.pose_stamped_msg(types, int(t), p, q)

    first = int(min(recording.imu_t_ns[0], recording.groundtruth.t_ns[0],
                    recording.frames[0].t_ns if recording.frames else recording.imu_t_ns[0]))
    tf = msgs.tf_static_msg(types, cfg.T_BC, first)
    if recording.stereo:
        tf = with_cam1_transform(tf, types, cfg.camera_T_BC(1), first)
    stream = [StreamMessage("/tf_static", first, tf)]
    stream += [StreamMessage(topic, t, message) for t, _, topic, message
               in heapq.merge(imu(), images(), groundtruth(), key=lambda item: item[:2])]
    return stream


def with_cam1_transform(tf: Any, types: msgs.MessageTypes, T_BC1: np.ndarray,
                        t_ns: int) -> Any:
    """A /tf_static message with imu0 -> cam1 added to its transforms (one latched message
    holds them all: a later one would replace it for late subscribers)."""
    extra = msgs.tf_static_msg(types, T_BC1, t_ns, child="cam1")
    return dataclasses.replace(tf, transforms=[*tf.transforms, *extra.transforms])


def bag_stream(path: str | Path, start_offset_s: float = 0.0,
               duration_s: float | None = None) -> tuple[dict[str, str], list[StreamMessage]]:
    """The EuRoC-style topics of an existing bag (those of :data:`STEREO_TOPICS` it has,
    with their types) and its messages in log order, cut to ``duration_s`` from
    ``start_offset_s`` after its first message (default: to the end).

    Latched /tf_static messages from before the cut are kept, logged at the cut's start:
    a player delivers them to late subscribers, and without the extrinsic the cut would
    not be the same recording. Raises BagError for an unreadable bag, ValueError for a cut
    outside it.
    """
    summary = bag_summary(path)
    topics = {name: info.msgtype for name, info in summary.topics.items()
              if name in STEREO_TOPICS}
    if not topics:
        raise BagError(f"{path}: none of the topics {', '.join(TOPICS)} is in the bag")
    start = summary.start_ns + round(start_offset_s * NS_PER_S)
    end = None if duration_s is None else start + round(duration_s * NS_PER_S)
    if start > summary.end_ns:
        raise ValueError(f"{path}: --start-offset {start_offset_s:g} s is past the bag's end "
                         f"({summary.duration_s:.1f} s)")
    stream: list[StreamMessage] = []
    for item in read_logged(path, {name: STEREO_TOPICS[name] for name in topics}):
        if end is not None and item.log_ns > end:
            break
        if item.log_ns >= start:
            stream.append(StreamMessage(item.topic, item.log_ns, item.msg))
        elif item.topic == "/tf_static":
            stream.append(StreamMessage(item.topic, start, item.msg))
    if not any(item.log_ns > start for item in stream):
        raise ValueError(f"{path}: no messages in the cut from {start_offset_s:g} s")
    return topics, stream


def write_stream(out: str | Path, stream: Iterable[StreamMessage],
                 topics: Mapping[str, str] = TOPICS, storage: str = "mcap") -> dict[str, int]:
    """Write ``stream`` as a bag declaring ``topics`` (name -> type; /tf_static latched);
    returns the message count per topic."""
    with BagWriter(out, storage=storage) as bag:
        for topic, msgtype in topics.items():
            bag.add_topic(topic, msgtype, latched=topic == "/tf_static")
        for topic, t, message in stream:
            bag.write(topic, t, message)
        return dict(bag.counts)

