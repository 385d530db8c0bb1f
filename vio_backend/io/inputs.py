"""From ROS messages to estimator calls: the part of a host that must never drift.

The rclpy node and the offline replay both hand their messages to an ``InputAdapter``.
It converts them (``messages``), counts and reports what it had to drop, and notices time
going backwards (a looped bag, a restarted ``ros2 bag play``), which resets the estimator.
Warnings are rate-limited per kind so a broken publisher cannot flood the log.

The estimator uses the cameras ``0 .. cameras.count - 1`` (cam0 alone, or the stereo pair
cam0 and cam1). Their rows reach it with their ``camera_ids``; rows of other cameras (a
VINS-Fusion front-end in stereo mode repeats every matched point with ``camera_id`` 1, which
a monocular configuration does not use) are dropped here, counted as
``features_other_camera`` and warned about once.

No single message may end the host: an exception the estimator raises while taking a
message, instead of turning it into one of its own recoveries, is a defect, but one
that must cost a restart, not the process. The adapter logs it once per kind (type and
place), counts it, resets the estimator as ``~/reset`` would, and goes on. Hosts notice
the reset through ``counters.estimator_exceptions``.

Raw-pixel tracks (``features.raw_pixels``): a front-end that publishes distorted pixels
instead of normalized points gets them undistorted here, each camera's rows with that
camera's own model: the intrinsics of the newest ``camera_info`` message of that camera
(``features.use_camera_info``; the host says which camera a message belongs to, from its
topic ``camN/camera_info``) or, until one arrives, those of the camera's parameters
(``camera.*`` for cam0, ``camera1.*`` for cam1). The pixels are the ``u``, ``v`` channels,
or the points' x, y when the message has no such channels.
"""
from __future__ import annotations

import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..core.camera import CameraModel
from ..core.config import MAX_CAMERAS
from ..core.estimator import Estimator, KeyframeOutput
from ..core.types import FeatureFrame, ImuSample
from .messages import (MessageError, ParsedFeatures, camera_from_info, features_from_msg,
                       imu_from_msg)

# An IMU stamp this far behind the newest one is a jump back in time, not a late sample.
TIME_JUMP_BACK_NS = 500_000_000
WARN_EVERY_NS = 5_000_000_000  # at most one warning per kind per 5 s of data time
NO_CAM1_WARN_AFTER = 40  # feature messages (2 s at 20 Hz) a stereo rig waits for cam1 rows
CONFIGURED, FROM_CAMERA_INFO = "configured", "camera_info"  # where a camera's model came from


def camera_info_topic(camera: int) -> str:
    """The (relative) camera_info topic of camera ``camera``: ``cam0/camera_info``, ...
    Hosts subscribe it, or read it from a bag with a leading '/', and pass ``camera``
    to :meth:`InputAdapter.on_camera_info` with every message."""
    return f"cam{int(camera)}/camera_info"


@dataclass
class InputCounters:
    imu_messages: int = 0
    feature_messages: int = 0
    malformed_feature_messages: int = 0
    dropped_features: int = 0
    imu_refused: int = 0
    time_jumps: int = 0
    camera_info_messages: int = 0
    malformed_camera_info: int = 0
    features_other_camera: int = 0  # rows of cameras beyond cameras.count, dropped
    estimator_exceptions: int = 0  # each followed by an estimator reset


@dataclass
class InputAdapter:
    """Feeds one estimator; ``warn`` receives human-readable, rate-limited warnings.

    ``n_cams``, ``raw_pixels``, ``use_camera_info`` and ``camera_count`` default (None) to
    the estimator's configuration (``features.*``, ``cameras.count``), so every host reads
    them the same way. ``cameras`` holds one model per camera in use, the ones raw pixels
    are undistorted with (default: ``CameraModel.from_config(cfg, camera)``); a camera's
    camera_info message replaces its model, and ``camera_sources`` says for each camera
    where its model came from (``configured`` or ``camera_info``).
    """

    estimator: Estimator
    warn: Callable[[str], None] = print
    n_cams: int | None = None
    raw_pixels: bool | None = None
    use_camera_info: bool | None = None
    camera_count: int | None = None
    cameras: list[CameraModel] | None = None
    counters: InputCounters = field(default_factory=InputCounters)
    _last_imu_ns: int | None = None
    _last_warned: dict = field(default_factory=dict)
    _exception_kinds: set = field(default_factory=set)
    _cam1_seen: bool = False
    _extrinsic_warned: bool = False

    def __post_init__(self) -> None:
        cfg = self.estimator.cfg
        if self.n_cams is None:
            self.n_cams = int(cfg["features.n_cams"])
        if self.raw_pixels is None:
            self.raw_pixels = bool(cfg["features.raw_pixels"])
        if self.use_camera_info is None:
            self.use_camera_info = bool(cfg["features.use_camera_info"])
        if self.camera_count is None:
            self.camera_count = int(cfg["cameras.count"])
        if not 1 <= self.camera_count <= MAX_CAMERAS:
            raise ValueError(f"camera_count must be 1 .. {MAX_CAMERAS}, got {self.camera_count}")
        if self.cameras is None:
            self.cameras = [CameraModel.from_config(cfg, c) for c in range(self.camera_count)]
        self.cameras = list(self.cameras)
        if len(self.cameras) != self.camera_count:
            raise ValueError(f"{len(self.cameras)} camera models for {self.camera_count} cameras")
        self.camera_sources = [CONFIGURED] * self.camera_count

    @property
    def camera(self) -> CameraModel:
        """cam0's model (the only one of a monocular configuration)."""
        return self.cameras[0]

    @camera.setter
    def camera(self, model: CameraModel) -> None:
        self.cameras[0] = model

    @property
    def camera_source(self) -> str:
        """Where cam0's model came from (``camera_sources`` has every camera's)."""
        return self.camera_sources[0]

    @property
    def wants_camera_info(self) -> bool:
        """Whether camera_info messages change anything (hosts subscribe only then)."""
        return bool(self.raw_pixels and self.use_camera_info)

    def camera_info_topics(self) -> list[tuple[str, int]]:
        """(relative topic, camera) of every camera_info a host should subscribe: one per
        camera in use when camera_info changes anything, none otherwise."""
        if not self.wants_camera_info:
            return []
        return [(camera_info_topic(c), c) for c in range(self.camera_count)]

    def _warn(self, kind: str, t_ns: int, text: str) -> None:
        last = self._last_warned.get(kind)
        if last is None or abs(t_ns - last) >= WARN_EVERY_NS:
            self._last_warned[kind] = t_ns
            self.warn(text)

    def on_imu(self, msg: Any) -> list[KeyframeOutput]:
        sample = imu_from_msg(msg)
        self.counters.imu_messages += 1
        if self._last_imu_ns is not None and sample.t_ns < self._last_imu_ns - TIME_JUMP_BACK_NS:
            jump = (self._last_imu_ns - sample.t_ns) * 1e-9
            self.counters.time_jumps += 1
            self.warn(f"time jumped back by {jump:.2f} s (looped or restarted bag): "
                      "resetting the estimator")
            self.estimator.reset(f"time jumped back by {jump:.2f} s")
            self._last_imu_ns = None
        refused_before = self._imu_refusals()
        outputs = self._guarded(self.estimator.add_imu, sample, sample.t_ns)
        if self._imu_refusals() > refused_before:
            self.counters.imu_refused += 1
            self._warn("imu", sample.t_ns, "IMU sample refused (non-finite, beyond range, "
                       f"repeated or too late); {self.counters.imu_refused} so far")
        elif self._last_imu_ns is None or sample.t_ns > self._last_imu_ns:
            self._last_imu_ns = sample.t_ns
        return outputs

    def _imu_refusals(self) -> int:
        c = self.estimator.imu.counters
        return c.duplicates + c.non_finite + c.implausible + c.out_of_order_dropped

    def on_features(self, msg: Any) -> list[KeyframeOutput]:
        self.counters.feature_messages += 1
        try:
            parsed = features_from_msg(msg, self.n_cams)
        except MessageError as exc:
            self.counters.malformed_feature_messages += 1
            t_ns = self._last_imu_ns or 0
            self._warn("features", t_ns, f"feature message dropped: {exc} "
                       f"({self.counters.malformed_feature_messages} so far)")
            return []
        if self.raw_pixels:
            parsed = self._undistort(parsed)
        if parsed.dropped:
            self.counters.dropped_features += parsed.dropped
            self._warn("feature values", parsed.frame.t_ns,
                       f"{parsed.dropped} unusable features dropped (non-finite or bad id); "
                       f"{self.counters.dropped_features} so far")
        frame = self._camera_rows(parsed.frame)
        self._check_stereo_input(frame)
        outputs = self._guarded(self.estimator.add_features, frame, frame.t_ns)
        self._check_extrinsic()
        return outputs

    def _check_extrinsic(self) -> None:
        """Warn once when the estimator finds camera.T_BC's rotation at odds with the
        images and the gyro (``core.extrinsic_check``)."""
        verdict = self.estimator.extrinsic_check.verdict
        if verdict is None or verdict.ok or self._extrinsic_warned:
            return
        self._extrinsic_warned = True
        self.warn(verdict.message)

    def _check_stereo_input(self, frame: FeatureFrame) -> None:
        """Warn once when a stereo configuration gets no cam1 rows at all: a monocular
        front-end, or the unnamed 5-channel layout with ``features.n_cams`` 1, would
        otherwise run as mono without a word."""
        if self.camera_count < 2 or self._cam1_seen:
            return
        if np.any(frame.camera_ids == 1):
            self._cam1_seen = True
        elif self.counters.feature_messages == NO_CAM1_WARN_AFTER:
            self.warn(f"cameras.count is 2 but none of the first {NO_CAM1_WARN_AFTER} "
                      "feature messages has a cam1 row (camera_id 1): running on cam0 "
                      "alone. A stereo front-end's 5-channel messages need "
                      "features.n_cams 2.")

    def _camera_rows(self, frame: FeatureFrame) -> FeatureFrame:
        """The frame without the rows of cameras not in use (counted, warned about once)."""
        other = frame.camera_ids >= self.camera_count
        if not np.any(other):
            return frame
        if not self.counters.features_other_camera:
            cameras = sorted({int(c) for c in frame.camera_ids[other]})
            used = " and ".join(f"cam{c}" for c in range(self.camera_count))
            self.warn(f"features of camera_id {', '.join(map(str, cameras))} dropped: "
                      f"cameras.count is {self.camera_count}, only {used} "
                      f"{'is' if self.camera_count == 1 else 'are'} calibrated and used "
                      "(counted as features_other_camera; this warning is not repeated)")
        self.counters.features_other_camera += int(np.count_nonzero(other))
        keep = ~other
        return FeatureFrame(frame.t_ns, frame.ids[keep], frame.xy[keep], frame.camera_ids[keep])

    def _guarded(self, call: Callable[[Any], list[KeyframeOutput]],
                 item: FeatureFrame | ImuSample, t_ns: int) -> list[KeyframeOutput]:
        """``call(item)``, or after an exception the estimator did not recover from: a log
        line once per kind, the count, and an estimator reset (its outputs are lost)."""
        try:
            return call(item)
        except Exception as exc:  # noqa: BLE001 - the last resort, by design
            self.counters.estimator_exceptions += 1
            where = _where(exc)
            first_line = (str(exc).strip().splitlines() or [""])[0]
            kind = (type(exc).__name__, where)
            if kind not in self._exception_kinds:
                self._exception_kinds.add(kind)
                self.warn(f"the estimator raised {type(exc).__name__} at {where} on the "
                          f"message stamped {t_ns * 1e-9:.3f} s: {first_line}; resetting "
                          f"the estimator ({self.counters.estimator_exceptions} so far; "
                          "further ones of this kind are counted, not logged)")
            self.estimator.reset(f"internal error: {type(exc).__name__}: {first_line}")
            return []

    def on_camera_info(self, msg: Any, camera: int = 0) -> None:
        """Take the intrinsics of camera ``camera``'s sensor_msgs/CameraInfo (the host
        knows which camera from the topic: 0 for ``cam0/camera_info``, 1 for
        ``cam1/camera_info``) for the undistortion of that camera's raw pixels. A message
        of a camera the configuration does not use is counted and ignored."""
        camera = int(camera)
        if not 0 <= camera < MAX_CAMERAS:
            raise ValueError(f"camera {camera} is not one of the {MAX_CAMERAS} a rig may have")
        self.counters.camera_info_messages += 1
        if not self.wants_camera_info or camera >= self.camera_count:
            return
        try:
            model = camera_from_info(msg)
        except MessageError as exc:
            self.counters.malformed_camera_info += 1
            # a monocular configuration keeps the words it always had
            whose = "" if self.camera_count == 1 else f"cam{camera} "
            of_camera = "" if self.camera_count == 1 else f" of cam{camera}"
            self._warn(f"camera_info {camera}", self._last_imu_ns or 0,
                       f"{whose}camera_info ignored: {exc} "
                       f"({self.counters.malformed_camera_info} so far); raw pixels{of_camera} "
                       f"are undistorted with the {self.camera_sources[camera]} intrinsics")
            return
        self.cameras[camera] = model
        self.camera_sources[camera] = FROM_CAMERA_INFO

    def _undistort(self, parsed: ParsedFeatures) -> ParsedFeatures:
        """Replace the frame's points by the undistorted normalized coordinates of its raw
        pixels (the u, v channels, or the points themselves), each camera's rows with that
        camera's model; unusable results are dropped. Rows of cameras not in use are left
        as they are (``_camera_rows`` drops them)."""
        frame = parsed.frame
        pixels = np.asarray(parsed.uv if parsed.uv is not None else frame.xy,
                            dtype=float).reshape(len(frame), 2)
        xy = np.array(frame.xy, dtype=float).reshape(len(frame), 2)
        for camera, model in enumerate(self.cameras):
            rows = np.flatnonzero(frame.camera_ids == camera)
            if len(rows):
                xy[rows] = model.undistort(pixels[rows])
        keep = np.flatnonzero(np.all(np.isfinite(xy), axis=1))
        undistorted = FeatureFrame(frame.t_ns, frame.ids[keep], xy[keep],
                                   frame.camera_ids[keep])
        return ParsedFeatures(undistorted, np.asarray(pixels)[keep],
                              None if parsed.velocity is None else parsed.velocity[keep],
                              parsed.dropped + len(frame) - len(keep))


def _where(exc: BaseException) -> str:
    """``file.py:line in function`` of the innermost Python frame the exception left."""
    frames = traceback.extract_tb(exc.__traceback__)
    if not frames:
        return "unknown place"
    last = frames[-1]
    return f"{Path(last.filename).name}:{last.lineno} in {last.name}"
