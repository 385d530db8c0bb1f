"""From ROS messages to estimator calls: the part of a host that must never drift.

The rclpy node and the offline replay both hand their messages to an ``InputAdapter``.
It converts them (``messages``), counts and reports what it had to drop, and notices time
going backwards (a looped bag, a restarted ``ros2 bag play``), which resets the estimator.
Warnings are rate-limited per kind so a broken publisher cannot flood the log.

The estimator calibrates one camera, so rows of other cameras (a VINS-Fusion front-end in
stereo mode repeats every matched point with ``camera_id`` 1) are dropped here, counted
and warned about once.

No single message may end the host: an exception the estimator raises while taking a
message, instead of turning it into one of its own recoveries, is a defect, but one
that must cost a restart, not the process. The adapter logs it once per kind (type and
place), counts it, resets the estimator as ``~/reset`` would, and goes on. Hosts notice
the reset through ``counters.estimator_exceptions``.

Raw-pixel tracks (``features.raw_pixels``): a front-end that publishes distorted pixels
instead of normalized points gets them undistorted here, with the intrinsics of the newest
``camera_info`` message (``features.use_camera_info``) or, until one arrives, those of the
``camera.*`` parameters. The pixels are the ``u``, ``v`` channels, or the points' x, y when
the message has no such channels.
"""
from __future__ import annotations

import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..core.camera import CameraModel
from ..core.estimator import Estimator, KeyframeOutput
from ..core.types import FeatureFrame, ImuSample
from .messages import (MessageError, ParsedFeatures, camera_from_info, features_from_msg,
                       imu_from_msg)

# An IMU stamp this far behind the newest one is a jump back in time, not a late sample.
TIME_JUMP_BACK_NS = 500_000_000
WARN_EVERY_NS = 5_000_000_000  # at most one warning per kind per 5 s of data time
CAMERA = 0  # the one camera the configuration describes (camera.*)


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
    features_other_camera: int = 0  # rows of cameras other than cam0, dropped
    estimator_exceptions: int = 0  # each followed by an estimator reset


@dataclass
class InputAdapter:
    """Feeds one estimator; ``warn`` receives human-readable, rate-limited warnings.

    ``n_cams``, ``raw_pixels`` and ``use_camera_info`` default (None) to the estimator's
    configuration (``features.*``), so every host reads them the same way; ``camera`` is
    the model raw pixels are undistorted with until a camera_info message replaces it
    (default: the ``camera.*`` parameters).
    """

    estimator: Estimator
    warn: Callable[[str], None] = print
    n_cams: int | None = None
    raw_pixels: bool | None = None
    use_camera_info: bool | None = None
    camera: CameraModel | None = None
    counters: InputCounters = field(default_factory=InputCounters)
    _last_imu_ns: int | None = None
    _last_warned: dict = field(default_factory=dict)
    _exception_kinds: set = field(default_factory=set)

    def __post_init__(self) -> None:
        cfg = self.estimator.cfg
        if self.n_cams is None:
            self.n_cams = int(cfg["features.n_cams"])
        if self.raw_pixels is None:
            self.raw_pixels = bool(cfg["features.raw_pixels"])
        if self.use_camera_info is None:
            self.use_camera_info = bool(cfg["features.use_camera_info"])
        if self.camera is None:
            self.camera = CameraModel.from_config(cfg)
        self.camera_source = "configured"

    @property
    def wants_camera_info(self) -> bool:
        """Whether camera_info messages change anything (hosts subscribe only then)."""
        return bool(self.raw_pixels and self.use_camera_info)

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
        return self._guarded(self.estimator.add_features, frame, frame.t_ns)

    def _camera_rows(self, frame: FeatureFrame) -> FeatureFrame:
        """The frame without the rows of other cameras (counted, warned about once)."""
        other = frame.camera_ids != CAMERA
        if not np.any(other):
            return frame
        if not self.counters.features_other_camera:
            cameras = sorted({int(c) for c in frame.camera_ids[other]})
            self.warn(f"features of camera_id {', '.join(map(str, cameras))} dropped: only "
                      f"cam0 is calibrated and used (counted as features_other_camera; "
                      "this warning is not repeated)")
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

    def on_camera_info(self, msg: Any) -> None:
        """Take the intrinsics of a sensor_msgs/CameraInfo for raw-pixel undistortion."""
        self.counters.camera_info_messages += 1
        if not self.wants_camera_info:
            return
        try:
            camera = camera_from_info(msg)
        except MessageError as exc:
            self.counters.malformed_camera_info += 1
            self._warn("camera_info", self._last_imu_ns or 0,
                       f"camera_info ignored: {exc} ({self.counters.malformed_camera_info} "
                       "so far); raw pixels are undistorted with the "
                       f"{self.camera_source} intrinsics")
            return
        self.camera = camera
        self.camera_source = "camera_info"

    def _undistort(self, parsed: ParsedFeatures) -> ParsedFeatures:
        """Replace the frame's points by the undistorted normalized coordinates of its raw
        pixels (the u, v channels, or the points themselves); unusable results are dropped."""
        frame = parsed.frame
        pixels = parsed.uv if parsed.uv is not None else frame.xy
        xy = self.camera.undistort(pixels) if len(frame) else np.zeros((0, 2))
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
