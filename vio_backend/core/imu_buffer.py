"""Time-ordered IMU samples, cut exactly at keyframe stamps.

Preintegration between two keyframes needs the samples of [t0, t1] and nothing else. The
keyframe stamps (image times) fall between IMU samples, so the buffer interpolates a
sample at each cut: the interval before a cut ends there and the next one starts there,
and no stretch of time is lost or integrated twice. GTSAM throws for dt <= 0, so repeated
stamps are dropped here, at the door.
"""
from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from .types import ImuSample


@dataclass
class ImuCounters:
    """What the buffer refused, for diagnostics."""

    duplicates: int = 0
    out_of_order_dropped: int = 0  # older than the last cut: already integrated past
    late_accepted: int = 0  # out of order but not yet integrated: inserted in order
    non_finite: int = 0
    implausible: int = 0  # beyond the sensor's range: a glitch, not motion


def _beyond(v: np.ndarray, limit: float) -> bool:
    """|v| > limit, without overflowing on absurd values (a corrupt message)."""
    return math.hypot(*v) > limit


class ImuBuffer:
    """Samples sorted by stamp; late samples are accepted while they are still ahead of
    the last cut (they have not been integrated yet), and dropped otherwise."""

    def __init__(self, retain_ns: int = 0, max_acc: float = np.inf,
                 max_gyro: float = np.inf, max_platform_acc: float = np.inf,
                 gravity: float = 9.81, window: int = 10) -> None:
        self.retain_ns = retain_ns  # history kept behind the last cut (rest detection)
        self.max_acc = max_acc
        self.max_gyro = max_gyro
        self.max_platform_acc = max_platform_acc
        self.gravity = gravity
        self._received: deque[tuple[int, np.ndarray]] = deque(maxlen=window)
        self._received_sum = np.zeros(3)  # of the accelerations in _received
        self._t: list[int] = []
        self._acc: list[np.ndarray] = []
        self._gyro: list[np.ndarray] = []
        self._consumed_until: int | None = None
        self.counters = ImuCounters()

    def __len__(self) -> int:
        return len(self._t)

    @property
    def last_t_ns(self) -> int | None:
        return self._t[-1] if self._t else None

    @property
    def first_t_ns(self) -> int | None:
        return self._t[0] if self._t else None

    def add(self, sample: ImuSample) -> bool:
        """Insert a sample; returns False (and counts why) when it is refused."""
        acc = np.asarray(sample.acc, dtype=float)
        gyro = np.asarray(sample.gyro, dtype=float)
        if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(gyro))):
            self.counters.non_finite += 1
            return False
        if _beyond(acc, self.max_acc) or _beyond(gyro, self.max_gyro):
            self.counters.implausible += 1
            return False
        if self._sustained_burst(int(sample.t_ns), acc):
            return False
        t = int(sample.t_ns)
        if self._consumed_until is not None and t <= self._consumed_until:
            self.counters.out_of_order_dropped += 1
            return False
        if not self._t or t > self._t[-1]:
            self._t.append(t)
            self._acc.append(acc)
            self._gyro.append(gyro)
            return True
        i = bisect.bisect_left(self._t, t)
        if self._t[i] == t:
            self.counters.duplicates += 1
            return False
        self.counters.late_accepted += 1
        self._t.insert(i, t)
        self._acc.insert(i, acc)
        self._gyro.insert(i, gyro)
        return True

    def _sustained_burst(self, t: int, acc: np.ndarray) -> bool:
        """A burst of readings each within range but together not a motion: the mean
        specific force over the last few samples (vibration averages out) departs from
        gravity by more than any airframe accelerates. The burst's samples still in the
        buffer are taken out with it, so what is left is an IMU gap."""
        if len(self._received) == self._received.maxlen:
            self._received_sum -= self._received[0][1]
        self._received.append((t, acc))
        self._received_sum += acc
        if len(self._received) < self._received.maxlen or not np.isfinite(self.max_platform_acc):
            return False
        mean = self._received_sum / len(self._received)
        if abs(math.hypot(*mean) - self.gravity) <= self.max_platform_acc:
            return False
        first = self._received[0][0]
        if self._consumed_until is not None:
            first = max(first, self._consumed_until + 1)
        lo = bisect.bisect_left(self._t, first)
        self.counters.implausible += 1 + len(self._t) - lo
        del self._t[lo:], self._acc[lo:], self._gyro[lo:]
        return True

    def covers(self, t_ns: int) -> bool:
        """True when samples exist at or after t_ns, so [.., t_ns] can be integrated."""
        return bool(self._t) and self._t[-1] >= t_ns

    def interpolate(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Linear interpolation of (acc, gyro) at t_ns (clamped at the ends)."""
        t = self._t
        if not t:
            raise LookupError("the IMU buffer is empty")
        if t_ns <= t[0]:
            return self._acc[0], self._gyro[0]
        if t_ns >= t[-1]:
            return self._acc[-1], self._gyro[-1]
        i = bisect.bisect_right(t, t_ns)
        t0, t1 = t[i - 1], t[i]
        s = (t_ns - t0) / (t1 - t0)
        acc = (1 - s) * self._acc[i - 1] + s * self._acc[i]
        gyro = (1 - s) * self._gyro[i - 1] + s * self._gyro[i]
        return acc, gyro

    def spacing_at(self, t_ns: int) -> int:
        """Time between the two real samples around ``t_ns`` (0 if it is a sample's stamp):
        a large value means ``t_ns`` falls in a gap of the IMU stream."""
        i = bisect.bisect_left(self._t, t_ns)
        if i < len(self._t) and self._t[i] == t_ns:
            return 0
        if i == 0 or i == len(self._t):
            return 0
        return self._t[i] - self._t[i - 1]

    def window(self, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Samples of [t0, t1] as arrays (t_ns, acc, gyro), with interpolated samples at both
        ends so the first stamp is exactly t0 and the last exactly t1."""
        if t1_ns <= t0_ns:
            raise ValueError(f"empty IMU window [{t0_ns}, {t1_ns}]")
        lo = bisect.bisect_right(self._t, t0_ns)
        hi = bisect.bisect_left(self._t, t1_ns)
        a0, g0 = self.interpolate(t0_ns)
        a1, g1 = self.interpolate(t1_ns)
        ts = [t0_ns, *self._t[lo:hi], t1_ns]
        accs = [a0, *self._acc[lo:hi], a1]
        gyros = [g0, *self._gyro[lo:hi], g1]
        return np.asarray(ts, dtype=np.int64), np.asarray(accs), np.asarray(gyros)

    def consume_until(self, t_ns: int) -> None:
        """Mark [.., t_ns] as integrated: later samples older than t_ns are refused, and
        samples older than ``retain_ns`` before the cut (and not needed to interpolate at
        it) are released."""
        self._consumed_until = t_ns if self._consumed_until is None else max(
            self._consumed_until, t_ns)
        keep = max(bisect.bisect_right(self._t, t_ns - self.retain_ns) - 1, 0)
        if keep:
            del self._t[:keep], self._acc[:keep], self._gyro[:keep]

    def samples_since(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All samples with stamp > t_ns (used by the rest detector and propagation)."""
        i = bisect.bisect_right(self._t, t_ns)
        return (np.asarray(self._t[i:], dtype=np.int64),
                np.asarray(self._acc[i:]).reshape(-1, 3), np.asarray(self._gyro[i:]).reshape(-1, 3))

    def clear(self) -> None:
        """Forget every sample (a reset); the refusal counters are kept."""
        counters = self.counters
        self.__init__(self.retain_ns, self.max_acc, self.max_gyro, self.max_platform_acc,
                      self.gravity, self._received.maxlen)
        self.counters = counters
