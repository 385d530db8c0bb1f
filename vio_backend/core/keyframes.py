"""When an image becomes a keyframe: time, parallax and tracked-feature count.

Every keyframe adds a pose, a velocity and a bias to the graph, so keyframes are taken
only when they bring information (the features moved enough, or many tracks were lost)
or when the IMU interval grows long (preintegration noise and bias drift grow with it).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import Config
from .types import FeatureFrame

# A keyframe this long after the one before it follows a camera gap (images missing: a
# blackout, a stalled front-end): the estimator solves it to convergence, and the fixed
# lag does not count the gap towards its window.
BLIND_INTERVAL_NS = 1_000_000_000

@dataclass(frozen=True)
class KeyframeDecision:
    is_keyframe: bool
    reason: str
    parallax_px: float  # median displacement of the tracks shared with the last keyframe
    tracked_ratio: float


class KeyframePolicy:
    """Compares each image with the last keyframe's features."""

    def __init__(self, cfg: Config) -> None:
        self.min_interval_ns = int(cfg["keyframe.min_interval_s"] * 1e9)
        self.max_interval_ns = int(cfg["keyframe.max_interval_s"] * 1e9)
        self.min_parallax_px = cfg["keyframe.min_parallax_px"]
        self.min_tracked_ratio = cfg["keyframe.min_tracked_ratio"]
        self.focal = float(np.mean(cfg["camera.intrinsics"][:2]))
        self._last_t: int | None = None
        self._last_ids = np.zeros(0, dtype=np.int64)  # sorted
        self._last_xy = np.zeros((0, 2))

    def reset(self) -> None:
        self._last_t = None
        self._last_ids = np.zeros(0, dtype=np.int64)
        self._last_xy = np.zeros((0, 2))

    def decide(self, frame: FeatureFrame) -> KeyframeDecision:
        if self._last_t is None:
            return KeyframeDecision(True, "first", 0.0, 1.0)
        dt = frame.t_ns - self._last_t
        ids = np.asarray(frame.ids, dtype=np.int64)
        at = np.minimum(np.searchsorted(self._last_ids, ids), max(len(self._last_ids) - 1, 0))
        common = (self._last_ids[at] == ids) if len(self._last_ids) else np.zeros(len(ids), bool)
        ratio = int(common.sum()) / max(len(self._last_ids), 1)
        # median: a few wrong associations must not fake motion (or hide rest)
        moved = np.hypot(*(np.asarray(frame.xy)[common] - self._last_xy[at[common]]).T)
        parallax = float(np.median(moved)) * self.focal if len(moved) else 0.0
        if dt < self.min_interval_ns:
            return KeyframeDecision(False, "too soon", parallax, ratio)
        if dt >= self.max_interval_ns:
            return KeyframeDecision(True, "time", parallax, ratio)
        if parallax >= self.min_parallax_px:
            return KeyframeDecision(True, "parallax", parallax, ratio)
        if len(self._last_ids) and ratio < self.min_tracked_ratio:
            return KeyframeDecision(True, "tracks lost", parallax, ratio)
        return KeyframeDecision(False, "no new information", parallax, ratio)

    def accept(self, frame: FeatureFrame) -> None:
        """Make ``frame`` the reference for the next decisions."""
        self._last_t = frame.t_ns
        ids = np.asarray(frame.ids, dtype=np.int64)
        order = np.argsort(ids, kind="stable")
        self._last_ids = ids[order]
        self._last_xy = np.asarray(frame.xy, dtype=float).reshape(-1, 2)[order]
