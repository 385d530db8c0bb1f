"""Everything the ROS 2 node does, except talking to rclpy.

:class:`NodeLogic` takes messages (any objects with the ROS 2 field names: rclpy messages in
the node, rosbags messages in the tests), drives the estimator through the same
:class:`~vio_backend.io.inputs.InputAdapter` as the offline replay, and returns the
messages to publish, built through a :class:`~vio_backend.io.messages.MessageTypes`
adapter. The node (``node.py``) only wires subscriptions to these methods and publishes
what they return, so what is published, when, with which stamp, frames and covariance,
and what diagnostics say, is all tested here without ROS.

Stamps: every output carries the stamp of the data it comes from (a keyframe's image
stamp, the newest IMU sample's stamp), never the time of publication, so outputs line up
with their inputs in a recording and under simulated time alike. Diagnostics carry the
newest data stamp too, and the node's clock before any data has come.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..core.config import Config, ConfigError
from ..core.covariance import odometry_covariances
from ..core.estimator import Estimator, KeyframeOutput
from ..core.geometry import rot_to_quat
from ..core.types import InitInfo, NavEstimate, TrackingState
from ..io.inputs import InputAdapter
from ..io.messages import (DIAGNOSTIC_ERROR, DIAGNOSTIC_OK, DIAGNOSTIC_WARN, DiagnosticReport,
                           MessageTypes, diagnostic_array_msg, odometry_msg, path_msg,
                           pose_stamped_msg, stamp_to_ns, tf_static_msg)
from .load import LoadShedder
from .parameters import queue_depth, runtime_changes

# A stamp gap longer than this many IMU periods means samples went missing.
GAP_FACTOR = 1.5
# Diagnostics warn when no IMU message has arrived for this long (wall time).
IMU_SILENCE_WARN_S = 2.0
DIAGNOSTIC_NAME = "vio_backend: estimator"

LEVELS = {
    TrackingState.TRACKING: DIAGNOSTIC_OK,
    TrackingState.WAITING_FOR_REST: DIAGNOSTIC_WARN,
    TrackingState.INITIALIZING: DIAGNOSTIC_WARN,
    TrackingState.RECOVERING: DIAGNOSTIC_ERROR,
    TrackingState.LOST: DIAGNOSTIC_ERROR,
}


class ImuGapCounter:
    """IMU samples missing from the received stream, found from stamp gaps.

    A gap longer than ``GAP_FACTOR`` nominal periods counts as ``round(gap * rate) - 1``
    missing samples. Whether they were lost in a full queue, by the transport, by the
    driver or by ``ros2 bag play``, the count says data is missing, not where.
    """

    def __init__(self, rate_hz: float) -> None:
        self.period_ns = 1e9 / rate_hz
        self.gaps = 0
        self.missing = 0
        self.largest_gap_ns = 0
        self._last_ns: int | None = None

    def observe(self, t_ns: int) -> int:
        """Account for one received stamp; returns the samples found missing before it."""
        if self._last_ns is None or t_ns <= self._last_ns:
            # first sample, or a repeated / late one (the input adapter counts those)
            self._last_ns = t_ns if self._last_ns is None else self._last_ns
            return 0
        gap = t_ns - self._last_ns
        self._last_ns = t_ns
        if gap <= GAP_FACTOR * self.period_ns:
            return 0
        missing = max(int(round(gap / self.period_ns)) - 1, 1)
        self.gaps += 1
        self.missing += missing
        self.largest_gap_ns = max(self.largest_gap_ns, gap)
        return missing

    def restart(self) -> None:
        """Forget the last stamp (time jumped back, or the estimator was reset)."""
        self._last_ns = None


@dataclass
class MiddlewareCounters:
    """Events the middleware reports on the input subscriptions."""

    messages_lost: int = 0
    incompatible_qos: int = 0


@dataclass
class Publications:
    """What one input produced: keyframe odometry, the IMU-rate odometry and its TF, and
    the path (set whenever it changed, including when it was cleared)."""

    odometry: list[Any] = field(default_factory=list)
    imu_odometry: Any | None = None
    tf: Any | None = None
    path: Any | None = None


class NodeLogic:
    """The node without rclpy: inputs in, messages to publish out.

    ``warn`` receives human-readable warnings (the node logs them); ``wall_clock`` gives
    seconds for the "no IMU data" check in diagnostics (monotonic; injectable for tests).
    """

    def __init__(self, cfg: Config, types: MessageTypes,
                 warn: Callable[[str], None] = print,
                 estimator: Estimator | None = None,
                 wall_clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self.types = types
        self.warn = warn
        self.estimator = estimator if estimator is not None else Estimator(cfg)
        self.adapter = InputAdapter(self.estimator, warn=warn)
        self.gaps = ImuGapCounter(cfg["imu.rate_hz"])
        self.middleware = MiddlewareCounters()
        self.queue_depth = queue_depth(cfg)
        self._wall_clock = wall_clock
        self._path: deque[Any] = deque(maxlen=self._path_maxlen(cfg))
        self._last_imu_odometry_ns: int | None = None
        self._last_data_ns = 0
        self._last_imu_wall: float | None = None
        self._missing_at_last_report = 0
        self._last_output: KeyframeOutput | None = None
        self.load = LoadShedder(int(cfg["node.max_input_lag_s"] * 1e9),
                                len(self.estimator.efforts) - 1)

    # ------------------------------------------------------------------ settings
    @staticmethod
    def _path_maxlen(cfg: Config) -> int | None:
        return cfg["node.path_max_poses"] or None

    @property
    def odom_frame(self) -> str:
        return self.cfg["frames.odom"]

    @property
    def base_frame(self) -> str:
        return self.cfg["frames.base_link"]

    def apply_parameters(self, changes: dict[str, Any]) -> str | None:
        """Run-time parameter changes: None when applied, else the reason for refusing."""
        try:
            cfg = runtime_changes(self.cfg, changes)
        except ConfigError as exc:
            return str(exc)
        self.cfg = cfg
        if self._path.maxlen != self._path_maxlen(cfg):
            self._path = deque(self._path, maxlen=self._path_maxlen(cfg))
        return None

    # ------------------------------------------------------------------ inputs
    def on_imu(self, msg: Any, now_ns: int | None = None) -> Publications:
        """One sensor_msgs/Imu: may complete keyframes; always advances the IMU odometry.
        ``now_ns``: the node's clock as the message is handled (for the lag, see load.py)."""
        t_ns = stamp_to_ns(msg.header.stamp)
        self._observe_lag(now_ns, t_ns)
        self._last_imu_wall = self._wall_clock()
        jumps = self.adapter.counters.time_jumps
        failures = self.adapter.counters.estimator_exceptions
        outputs = self.adapter.on_imu(msg)
        pubs = Publications()
        if self.adapter.counters.time_jumps != jumps:
            self.warn("the published path is cleared (time jumped back)")
            pubs.path = self._forget(t_ns)
        elif self.adapter.counters.estimator_exceptions != failures:
            pubs.path = self._forget_after_failure(max(self._last_data_ns, t_ns))
        self.gaps.observe(t_ns)
        self._last_data_ns = max(self._last_data_ns, t_ns)
        self._add_keyframes(outputs, pubs)
        est = self.estimator.imu_estimate()
        if est is not None and (self._last_imu_odometry_ns is None
                                or est.t_ns > self._last_imu_odometry_ns):
            self._last_imu_odometry_ns = est.t_ns
            pubs.imu_odometry = self.odometry(est)
            if self.cfg["frames.publish_tf"]:
                pubs.tf = self.transform(est)
        return pubs

    def on_features(self, msg: Any, now_ns: int | None = None) -> Publications:
        """One sensor_msgs/PointCloud of tracks: may complete keyframes."""
        t_ns = stamp_to_ns(msg.header.stamp)
        self._observe_lag(now_ns, t_ns)
        failures = self.adapter.counters.estimator_exceptions
        outputs = self.adapter.on_features(msg)
        pubs = Publications()
        if self.adapter.counters.estimator_exceptions != failures:
            pubs.path = self._forget_after_failure(max(self._last_data_ns, t_ns))
        self._last_data_ns = max(self._last_data_ns, t_ns)
        self._add_keyframes(outputs, pubs)
        return pubs

    def _observe_lag(self, now_ns: int | None, t_ns: int) -> None:
        """Shed or restore load when the lag behind the inputs crosses its bounds."""
        if not now_ns:  # no clock, or simulated time before the first /clock
            return
        level = self.load.observe(now_ns, t_ns)
        if level is not None:
            lowered = level > self.estimator.effort.level
            effort = self.estimator.set_effort(level)
            lag = self.load.lag_ns * 1e-9
            if lowered:
                self.warn(f"{lag:.2f} s behind the inputs: shedding load, effort level "
                          f"{level} ({effort.describe()})")
            else:
                self.warn(f"caught up with the inputs ({lag:.2f} s behind): effort level "
                          f"{level}{' (full effort)' if level == 0 else ''}")

    def camera_info_subscriptions(self) -> list[tuple[str, int]]:
        """(relative topic, camera) of the camera_info topics the node subscribes:
        ``cam0/camera_info`` (and ``cam1/camera_info`` with ``cameras.count`` 2) when raw
        pixels are undistorted with camera_info, none otherwise."""
        return self.adapter.camera_info_topics()

    def on_camera_info(self, msg: Any, camera: int = 0) -> None:
        """One sensor_msgs/CameraInfo of camera ``camera`` (0 from ``cam0/camera_info``, 1
        from ``cam1/camera_info``)."""
        self.adapter.on_camera_info(msg, camera)

    def reset(self, reason: str) -> Publications:
        """Forget everything and wait for rest again (the ``~/reset`` service)."""
        self.estimator.reset(reason)
        return Publications(path=self._forget(self._last_data_ns))

    def _forget_after_failure(self, t_ns: int) -> Any:
        """The estimator was reset after an exception (the adapter logged it): the path
        it published is void too."""
        self.warn("the published path is cleared (estimator reset after an internal error)")
        return self._forget(t_ns)

    def _forget(self, t_ns: int) -> Any:
        """After a reset or a jump back in time: restart the bookkeeping; returns the
        empty path that tells subscribers the old one is void."""
        self._path.clear()
        self.gaps.restart()
        self._last_imu_odometry_ns = None
        self._last_data_ns = t_ns
        return path_msg(self.types, t_ns, self.odom_frame, [])

    def _add_keyframes(self, outputs: list[KeyframeOutput], pubs: Publications) -> None:
        for output in outputs:
            est = output.estimate
            pubs.odometry.append(self.odometry(est))
            self._path.append(pose_stamped_msg(self.types, est.t_ns, est.p_WB,
                                               rot_to_quat(est.R_WB), self.odom_frame))
            self._last_output = output
        if outputs:
            pubs.path = path_msg(self.types, outputs[-1].estimate.t_ns, self.odom_frame,
                                 self._path)

    # ------------------------------------------------------------------ outputs
    def odometry(self, est: NavEstimate) -> Any:
        """nav_msgs/Odometry of an estimate: pose and covariance in odom, twist in base_link."""
        pose_cov, twist_cov = odometry_covariances(est, self.estimator.gyro_rate_variance)
        return odometry_msg(self.types, est, pose_cov, twist_cov, self.odom_frame,
                            self.base_frame)

    def transform(self, est: NavEstimate) -> Any:
        """tf2_msgs/TFMessage odom -> base_link at the estimate's stamp."""
        T = np.eye(4)
        T[:3, :3] = est.R_WB
        T[:3, 3] = est.p_WB
        return tf_static_msg(self.types, T, est.t_ns, self.odom_frame, self.base_frame)

    def static_transforms(self) -> Any | None:
        """base_link -> IMU frame (identity: base_link is the IMU frame), for /tf_static;
        None when ``frames.imu`` is empty or equal to base_link."""
        imu = self.cfg["frames.imu"]
        if not imu or imu == self.base_frame:
            return None
        return tf_static_msg(self.types, np.eye(4), 0, self.base_frame, imu)

    # ------------------------------------------------------------------ middleware events
    def on_message_lost(self, topic: str, count: int) -> str:
        self.middleware.messages_lost += count
        return (f"{topic}: the middleware lost {count} message(s) "
                f"({self.middleware.messages_lost} so far)")

    def on_incompatible_qos(self, topic: str, policy: str) -> str:
        self.middleware.incompatible_qos += 1
        return (f"{topic}: a publisher offers QoS incompatible with this subscription "
                f"(policy {policy}); nothing will be received from it")

    # ------------------------------------------------------------------ diagnostics
    def report(self) -> DiagnosticReport:
        """The estimator's diagnostic status: level from the tracking state (OK tracking;
        WARN waiting for rest or initializing, degraded (shedding load to keep up), IMU
        samples missing since the last report, or no IMU data lately; ERROR recovering or
        lost), and the key values."""
        est = self.estimator
        stats = est.stats
        state = est.state
        level = LEVELS[state]
        message = state.value if state == TrackingState.TRACKING else f"{state.value}: {est.reason}"
        new_missing = self.gaps.missing - self._missing_at_last_report
        self._missing_at_last_report = self.gaps.missing
        if new_missing and level == DIAGNOSTIC_OK:
            level = DIAGNOSTIC_WARN
            message = f"{message}; {new_missing} IMU samples missing since the last report"
        if est.effort.level > 0:
            level = max(level, DIAGNOSTIC_WARN)
            message = (f"degraded: {self.load.lag_ns * 1e-9:.2f} s behind the inputs, effort "
                       f"level {est.effort.level} ({est.effort.describe()}); {message}")
        silent_s = (None if self._last_imu_wall is None
                    else self._wall_clock() - self._last_imu_wall)
        if silent_s is not None and silent_s > IMU_SILENCE_WARN_S:
            level = max(level, DIAGNOSTIC_WARN)
            message = f"no IMU data for {silent_s:.0f} s; {message}"
        verdict = est.extrinsic_check.verdict
        if verdict is not None and not verdict.ok:
            level = max(level, DIAGNOSTIC_WARN)
            message = f"{message}; camera.T_BC looks wrong (see extrinsic_check)"
        imu = est.imu.counters
        inputs = self.adapter.counters
        last = self._last_output
        values = [
            ("state", state.value),
            ("reason", est.reason),
            ("backend", self.cfg["backend"]),
            ("keyframes", stats.keyframes),
            ("window_size", est.window_size),
            ("tracked_features", stats.tracks_in_graph),
            ("last_solve_ms", f"{stats.last_solve_ms:.1f}"),
            ("last_update_ms", f"{last.update_ms:.1f}" if last else "n/a"),
            ("effort_level", est.effort.level),
            ("input_lag_ms", f"{self.load.lag_ns * 1e-6:.0f}"),
            ("input_lag_worst_ms", f"{self.load.worst_lag_ns * 1e-6:.0f}"),
            ("effort_raised", self.load.raised),
            ("solver_failures", stats.solver_failures),
            # fixed-lag systems that were not positive definite (a point without depth),
            # solved with a weak pull instead of a restart
            ("solves_regularized", stats.solves_regularized),
            ("divergences", stats.divergences),
            ("resets", stats.resets),
            *_init_values(est.init_info),
            ("outliers_rejected", stats.outliers_rejected),
            # tracks started over because no single observation explained their failure
            ("tracks_cut", stats.tracks_cut),
            # a second track on one spot of an image (a tracker slid onto a feature)
            ("features_duplicate", stats.features_duplicate),
            ("zero_velocity_updates", stats.zero_velocity_updates),
            # tracks that joined a starved window (a hover) below tracks.min_parallax_deg
            ("tracks_low_parallax", stats.tracks_low_parallax),
            # the estimator's answer to IMU gaps: bridged (tracks kept) or restarted
            ("imu_gaps_bridged", stats.imu_gaps - stats.imu_gap_restarts),
            ("imu_gap_restarts", stats.imu_gap_restarts),
            # keyframes after more than a second without images (predicted by the IMU
            # alone), solved to convergence
            ("camera_gaps", stats.camera_gaps),
            # camera.T_BC's rotation against the images' and the gyro's turns
            ("extrinsic_check", stats.extrinsic_check or "not judged yet (the rig has not "
                                                          "turned enough)"),
            ("imu_messages", inputs.imu_messages),
            ("feature_messages", inputs.feature_messages),
            ("imu_samples_missing", self.gaps.missing),
            ("imu_gaps", self.gaps.gaps),
            ("imu_largest_gap_ms", f"{self.gaps.largest_gap_ns * 1e-6:.1f}"),
            ("imu_refused", inputs.imu_refused),
            ("imu_duplicates", imu.duplicates),
            ("imu_out_of_order_dropped", imu.out_of_order_dropped),
            ("imu_non_finite", imu.non_finite),
            ("imu_late_accepted", imu.late_accepted),
            ("feature_messages_malformed", inputs.malformed_feature_messages),
            ("features_dropped", inputs.dropped_features),
            ("features_other_camera", inputs.features_other_camera),
            # where each camera's intrinsics for raw pixels came from: configured, camera_info
            *((f"cam{c}_intrinsics", source)
              for c, source in enumerate(self.adapter.camera_sources)),
            ("estimator_exceptions", inputs.estimator_exceptions),
            ("time_jumps", inputs.time_jumps),
            ("middleware_messages_lost", self.middleware.messages_lost),
            ("incompatible_qos_events", self.middleware.incompatible_qos),
            ("input_queue_depth", self.queue_depth),
            ("last_error", stats.last_error or "none"),
        ]
        return DiagnosticReport(level, DIAGNOSTIC_NAME, message, "",
                                [(k, str(v)) for k, v in values])

    def diagnostics(self, clock_ns: int = 0) -> Any:
        """diagnostic_msgs/DiagnosticArray with :meth:`report`, at the newest data stamp;
        before any data, when there is none, at ``clock_ns`` (the node's clock): reports
        come at 1 Hz of wall time from the start, so the first ones precede the data."""
        return diagnostic_array_msg(self.types, self._last_data_ns or clock_ns,
                                    [self.report()])


def _init_values(info: InitInfo | None) -> list[tuple[str, Any]]:
    """How the running graph was started: the mode, when, and a moving start's figures."""
    if info is None:
        return [("init_mode_used", "n/a")]
    values: list[tuple[str, Any]] = [("init_mode_used", info.mode_used),
                                     ("init_t_s", f"{info.t_ns * 1e-9:.3f}"),
                                     ("init_waited_s", f"{info.waited_s:.2f}")]
    if info.scale is not None:
        values += [("init_scale", f"{info.scale:.4g}"),
                   ("init_scale_sigma", f"{info.scale_sigma:.3f}"),
                   ("init_gravity_norm_error", f"{info.gravity_norm_error:.4f}"),
                   ("init_alignment_residual", f"{info.alignment_residual:.4f}"),
                   ("init_pair_inliers", info.pair_inliers),
                   ("init_tracks", info.tracks),
                   ("init_scale_from", "stereo" if info.stereo_pairs else "imu")]
    return values
