"""Is the node keeping up with its inputs? If not, shed load rather than lag.

The node handles its callbacks one at a time, and nothing else runs during a solve (the
GTSAM wrapper holds the GIL), so a node slower than its inputs does not fail at once: the
middleware queues the messages, the node falls further behind every second, and when a
queue is full the oldest messages are lost. IMU samples lost that way cannot be bridged
well, and the estimate drifts off while the state still reads "tracking".

The lag is measured on every message as the node's clock minus the message's stamp: under
simulated time that is how far the processing is behind the player, and live how far it
is behind the sensor. Clocks and stamps can differ by a constant (a driver stamping with
another clock, transport delay), so the lag that counts is the excess over the least
delay seen in the last ``BASELINE_NS`` of data. Above ``node.max_input_lag_s`` the
effort level goes up by one, or by two beyond twice that (at most once per ``SETTLE_NS``,
so a change can take effect before the next), and after ``RECOVER_NS`` below a fifth of
it, down by one.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

BASELINE_NS = 60_000_000_000
BUCKET_NS = 1_000_000_000
SETTLE_NS = 500_000_000
RECOVER_NS = 5_000_000_000


@dataclass
class LoadShedder:
    """Turns (clock, stamp) pairs into an effort level between 0 and ``max_level``."""

    max_lag_ns: int
    max_level: int
    level: int = 0
    lag_ns: int = 0  # the newest excess lag
    worst_lag_ns: int = 0
    raised: int = 0  # how many times the level went up

    def __post_init__(self) -> None:
        self._minima: deque[tuple[int, int]] = deque()  # (bucket, least delay in it)
        self._last_change_ns: int | None = None
        self._calm_since_ns: int | None = None

    def observe(self, now_ns: int, stamp_ns: int) -> int | None:
        """Account for one message handled at ``now_ns``; returns the new level when it
        changes, else None."""
        delay = now_ns - stamp_ns
        bucket = stamp_ns // BUCKET_NS
        if self._minima and bucket < self._minima[-1][0]:
            self.restart()  # time went back: a looped bag or a restarted player
        if self._minima and self._minima[-1][0] == bucket:
            self._minima[-1] = (bucket, min(self._minima[-1][1], delay))
        else:
            self._minima.append((bucket, delay))
        while self._minima and self._minima[0][0] < bucket - BASELINE_NS // BUCKET_NS:
            self._minima.popleft()
        self.lag_ns = max(0, delay - min(d for _, d in self._minima))
        self.worst_lag_ns = max(self.worst_lag_ns, self.lag_ns)
        settled = self._last_change_ns is None or stamp_ns - self._last_change_ns >= SETTLE_NS
        if self.lag_ns > self.max_lag_ns:
            self._calm_since_ns = None
            if settled and self.level < self.max_level:
                self.raised += 1
                step = 2 if self.lag_ns > 2 * self.max_lag_ns else 1
                return self._change(min(self.level + step, self.max_level), stamp_ns)
            return None
        if self.lag_ns * 5 > self.max_lag_ns:
            self._calm_since_ns = None
            return None
        if self._calm_since_ns is None:
            self._calm_since_ns = stamp_ns
        if self.level > 0 and settled and stamp_ns - self._calm_since_ns >= RECOVER_NS:
            self._calm_since_ns = stamp_ns
            return self._change(self.level - 1, stamp_ns)
        return None

    def _change(self, level: int, stamp_ns: int) -> int:
        self.level = level
        self._last_change_ns = stamp_ns
        return level

    def restart(self) -> None:
        """Forget the delays seen (time jumped back); the level stays until it recovers."""
        self._minima.clear()
        self._last_change_ns = None
        self._calm_since_ns = None
