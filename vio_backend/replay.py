"""Offline replay: a recorded bag through the estimator, as fast as it goes, no ROS needed.

Messages are read in stamp order and handed to the same ``InputAdapter`` the node uses.
The outputs are those of DESIGN §5: ``trajectory.tum``, ``odometry/`` (a rosbag2 of the
published odometry, covariance included), ``metrics.json`` and ``trajectory.png``. If the
bag turns out to be truncated or corrupt half-way, everything computed so far is still
written and the caller gets the reason.
"""
from __future__ import annotations

import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, TextIO

import numpy as np

from .core.config import Config
from .core.covariance import odometry_covariances
from .core.estimator import Estimator, KeyframeOutput
from .core.geometry import rot_to_quat
from .eval.consistency import NeesResult, PublishedPose, pose_nees
from .eval.plots import plot_errors_with_bounds, plot_trajectory
from .eval.report import build_metrics, format_summary, write_metrics
from .io.bag import BagError, BagSummary, BagWriter, bag_summary, read_messages
from .io.groundtruth import Trajectory, read_trajectory, write_tum
from .io.inputs import InputAdapter
from .io.messages import RosbagsTypes, odometry_msg, posestamped_to_pose

TOPIC_IMU = "/imu0"
TOPIC_FEATURES = "/cam0/features"
TOPIC_GROUNDTRUTH = "/groundtruth"
TOPIC_ODOMETRY = "/vio/odometry"
REQUIRED = {TOPIC_IMU: "sensor_msgs/msg/Imu", TOPIC_FEATURES: "sensor_msgs/msg/PointCloud"}


@dataclass
class ReplayResult:
    """What a replay produced; ``error`` is the one-line reason it stopped early, if any."""

    out_dir: Path
    outputs: list[KeyframeOutput]
    metrics: dict[str, Any]
    error: str | None = None
    warnings: list[str] = field(default_factory=list)


class Progress:
    """A one-line progress bar on a terminal stream (bag time, keyframes, speed)."""

    def __init__(self, duration_s: float, stream: TextIO | None) -> None:
        self.duration_s = max(duration_s, 1e-9)
        self.stream = stream
        self._start = time.perf_counter()
        self._last_draw = 0.0

    def update(self, elapsed_s: float, keyframes: int, force: bool = False) -> None:
        if self.stream is None:
            return
        now = time.perf_counter()
        if not force and now - self._last_draw < 0.2:
            return
        self._last_draw = now
        frac = min(max(elapsed_s / self.duration_s, 0.0), 1.0)
        bar = "#" * int(frac * 30)
        speed = elapsed_s / max(now - self._start, 1e-9)
        self.stream.write(f"\rreplay [{bar:<30}] {100 * frac:5.1f}%  {elapsed_s:6.1f}/"
                          f"{self.duration_s:.1f} s  {keyframes:5d} keyframes  {speed:5.1f}x ")
        self.stream.flush()

    def close(self) -> None:
        if self.stream is not None:
            self.stream.write("\n")
            self.stream.flush()


def trajectory_of(outputs: list[KeyframeOutput]) -> Trajectory:
    """The keyframe estimates as a trajectory (body in odom)."""
    est = [o.estimate for o in outputs]
    return Trajectory(np.array([e.t_ns for e in est], dtype=np.int64),
                      np.array([e.p_WB for e in est]).reshape(-1, 3),
                      np.array([rot_to_quat(e.R_WB) for e in est]).reshape(-1, 4),
                      velocities=np.array([e.v_W for e in est]).reshape(-1, 3))


def _check_topics(bag: Path) -> BagSummary:
    summary = bag_summary(bag)
    topics = summary.topics
    for topic, msgtype in REQUIRED.items():
        if topic not in topics:
            raise BagError(f"{bag}: no {topic} topic (has: {', '.join(sorted(topics)) or 'none'})")
        if topics[topic].msgtype != msgtype:
            raise BagError(f"{bag}: {topic} has type {topics[topic].msgtype}, expected {msgtype}")
    return summary


def run_replay(bag: str | Path, out_dir: str | Path, cfg: Config,
               groundtruth: str | Path | None = None, stream: TextIO | None = sys.stderr,
               warn: Callable[[str], None] | None = None,
               arrival_order: bool = False) -> ReplayResult:
    """Replay ``bag`` into ``out_dir``. Raises BagError only when nothing could be read;
    a failure part-way is reported in ``ReplayResult.error`` after writing the outputs.

    ``arrival_order`` feeds the messages in log order, as a live node receives them, so
    the estimator's own handling of late and repeated samples is what gets exercised."""
    bag = Path(bag)
    out_dir = Path(out_dir)
    summary = _check_topics(bag)
    reference = read_trajectory(groundtruth) if groundtruth is not None else None
    warnings: list[str] = []

    def record(text: str) -> None:
        warnings.append(text)
        if warn is not None:
            warn(text)

    estimator = Estimator(cfg)
    adapter = InputAdapter(estimator, warn=record)
    outputs: list[KeyframeOutput] = []
    gt_rows: list[tuple[int, np.ndarray, np.ndarray]] = []
    topics: dict[str, str | None] = dict(REQUIRED)
    if reference is None and TOPIC_GROUNDTRUTH in summary.topics:
        topics[TOPIC_GROUNDTRUTH] = "geometry_msgs/msg/PoseStamped"
    # each camera's own camera_info (cameras.count of them, with raw pixels only), and
    # which camera a message on it belongs to
    camera_info = {"/" + topic: camera for topic, camera in adapter.camera_info_topics()
                   if "/" + topic in summary.topics}
    topics.update({topic: "sensor_msgs/msg/CameraInfo" for topic in camera_info})
    progress = Progress(summary.duration_s, stream)
    t_first: int | None = None
    error = None
    start = time.perf_counter()
    try:
        for topic, _, t_ns, msg in read_messages(bag, topics, arrival_order=arrival_order):
            t_first = t_ns if t_first is None else t_first
            if topic == TOPIC_IMU:
                outputs += adapter.on_imu(msg)
            elif topic == TOPIC_FEATURES:
                outputs += adapter.on_features(msg)
            elif topic in camera_info:
                adapter.on_camera_info(msg, camera_info[topic])
            else:
                pose = posestamped_to_pose(msg)
                gt_rows.append((pose.t_ns, pose.position, pose.quat_xyzw))
            progress.update((t_ns - t_first) * 1e-9, len(outputs))
    except BagError as exc:
        error = str(exc)
    wall = time.perf_counter() - start
    progress.update(summary.duration_s if error is None else 0.0, len(outputs), force=True)
    progress.close()

    if reference is None and gt_rows:
        gt_rows.sort(key=lambda row: row[0])
        reference = Trajectory(np.array([r[0] for r in gt_rows], dtype=np.int64),
                               np.array([r[1] for r in gt_rows]), np.array([r[2] for r in gt_rows]))
    metrics = _write_outputs(out_dir, outputs, estimator, adapter, reference, wall,
                             summary.duration_s, error)
    return ReplayResult(out_dir, outputs, metrics, error, warnings)


def _final_state(estimator: Estimator, adapter: InputAdapter) -> dict[str, Any]:
    state: dict[str, Any] = {"state": estimator.state.value, "reason": estimator.reason,
                             "estimator": asdict(estimator.stats),
                             "inputs": asdict(adapter.counters),
                             "camera_sources": list(adapter.camera_sources),
                             "imu_buffer": asdict(estimator.imu.counters)}
    info = estimator.init_info
    # metrics.json keeps null for a non-finite number only: a figure that does not apply
    # (no graph started; a rest start's alignment figures) is left out
    state["init_mode_used"] = info.mode_used if info is not None else "none"
    if info is not None:
        state["init"] = {k: v for k, v in asdict(info).items() if v is not None}
    if estimator.latest is not None:
        nav = estimator.nav_estimate()
        state.update(t_ns=nav.t_ns, position_m=nav.p_WB, velocity_mps=nav.v_W,
                     quat_xyzw=rot_to_quat(nav.R_WB), bias_acc=nav.bias_acc,
                     bias_gyro=nav.bias_gyro)
    return state


def _write_outputs(out_dir: Path, outputs: list[KeyframeOutput], estimator: Estimator,
                   adapter: InputAdapter, reference: Trajectory | None, wall: float,
                   duration_s: float, error: str | None) -> dict[str, Any]:
    out_dir.mkdir(parents=True, exist_ok=True)
    trajectory = trajectory_of(outputs)
    write_tum(out_dir / "trajectory.tum", trajectory)
    _write_odometry_bag(out_dir / "odometry", outputs, estimator.gyro_rate_variance,
                        estimator.cfg)
    extra: dict[str, Any] = {"backend": estimator.cfg["backend"],
                             "solve_ms": _percentiles([o.solve_ms for o in outputs])}
    if error is not None:
        extra["error"] = error
    nees = _consistency(outputs, estimator.gyro_rate_variance, reference)
    if nees is not None:
        extra["consistency"] = nees.summary()
        plot_errors_with_bounds(out_dir / "errors.png", (nees.t_ns - nees.t_ns[0]) * 1e-9,
                                nees.errors, nees.sigmas,
                                title=f"pose error and ±3σ ({estimator.cfg['backend']})")
    metrics = build_metrics(num_keyframes=len(outputs), wall_time_s=wall,
                            bag_duration_s=duration_s,
                            keyframe_update_ms=[o.update_ms for o in outputs],
                            final_state=_final_state(estimator, adapter),
                            estimate=trajectory if len(trajectory) else None,
                            reference=reference, extra=extra)
    write_metrics(out_dir / "metrics.json", metrics)
    if len(trajectory):
        plot_trajectory(out_dir / "trajectory.png", trajectory, reference,
                        title=f"vio_backend ({estimator.cfg['backend']})")
    return metrics


def _consistency(outputs: list[KeyframeOutput], gyro_var: float,
                 reference: Trajectory | None) -> NeesResult | None:
    """NEES of the published poses (the covariance written to the odometry bag)."""
    if reference is None or len(outputs) < 2:
        return None
    published = [PublishedPose(o.estimate.t_ns, o.estimate.R_WB, o.estimate.p_WB,
                               odometry_covariances(o.estimate, gyro_var)[0]) for o in outputs]
    try:
        return pose_nees(published, reference)
    except ValueError:
        return None  # the ground truth does not cover the run


def _percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None}
    return {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99))}


def _write_odometry_bag(path: Path, outputs: list[KeyframeOutput], gyro_var: float,
                        cfg: Config) -> None:
    if path.exists():
        shutil.rmtree(path)
    with BagWriter(path) as writer:
        types = RosbagsTypes(writer.typestore)
        writer.add_topic(TOPIC_ODOMETRY, "nav_msgs/msg/Odometry")
        for output in outputs:
            pose_cov, twist_cov = odometry_covariances(output.estimate, gyro_var)
            msg = odometry_msg(types, output.estimate, pose_cov, twist_cov,
                               cfg["frames.odom"], cfg["frames.base_link"])
            writer.write(TOPIC_ODOMETRY, output.estimate.t_ns, msg)


def summary_text(result: ReplayResult) -> str:
    return format_summary(result.metrics)
