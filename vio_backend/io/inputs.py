"""From ROS messages to estimator calls: the part of a host that must never drift.

The rclpy node and the offline replay both hand their messages to an ``InputAdapter``.
It converts them (``messages``), counts and reports what it had to drop, and notices time
going backwards (a looped bag, a restarted ``ros2 bag play``), which resets the estimator.
Warnings are rate-limited per kind so a broken publisher cannot flood the log.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

from ..core.estimator import Estimator, KeyframeOutput
from .messages import MessageError, features_from_msg, imu_from_msg

# An IMU stamp this far behind the newest one is a jump back in time, not a late sample.
TIME_JUMP_BACK_NS = 500_000_000
WARN_EVERY_NS = 5_000_000_000  # at most one warning per kind per 5 s of data time


@dataclass
class InputCounters:
    imu_messages: int = 0
    feature_messages: int = 0
    malformed_feature_messages: int = 0
    dropped_features: int = 0
    imu_refused: int = 0
    time_jumps: int = 0


@dataclass
class InputAdapter:
    """Feeds one estimator; ``warn`` receives human-readable, rate-limited warnings."""

    estimator: Estimator
    warn: Callable[[str], None] = print
    n_cams: int = 1
    counters: InputCounters = field(default_factory=InputCounters)
    _last_imu_ns: int | None = None
    _last_warned: dict = field(default_factory=dict)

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
        outputs = self.estimator.add_imu(sample)
        if self._imu_refusals() > refused_before:
            self.counters.imu_refused += 1
            self._warn("imu", sample.t_ns, "IMU sample refused (non-finite, repeated or too "
                       f"late); {self.counters.imu_refused} so far")
        elif self._last_imu_ns is None or sample.t_ns > self._last_imu_ns:
            self._last_imu_ns = sample.t_ns
        return outputs

    def _imu_refusals(self) -> int:
        c = self.estimator.imu.counters
        return c.duplicates + c.non_finite + c.out_of_order_dropped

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
        if parsed.dropped:
            self.counters.dropped_features += parsed.dropped
            self._warn("feature values", parsed.frame.t_ns,
                       f"{parsed.dropped} unusable features dropped (non-finite or bad id); "
                       f"{self.counters.dropped_features} so far")
        return self.estimator.add_features(parsed.frame)
