"""Feature tracks as the estimator sees them: observations at keyframes only.

The front-end reports every image; the back-end keeps one observation per keyframe per
track (the smart factor of a track holds these), plus the newest image's observation of
each track for the keyframe decision. A track id never reappears once it ends, so a
track that is not seen in an image is finished.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .types import FeatureFrame


@dataclass
class Track:
    """One physical point's observations at keyframe indices: normalized coordinates
    ``xy`` (for parallax) and the same points as ideal-pinhole pixels ``uv`` (the smart
    factor's measurements), converted once when observed."""

    track_id: int
    keyframes: list[int] = field(default_factory=list)
    xy: list[np.ndarray] = field(default_factory=list)
    uv: list[np.ndarray] = field(default_factory=list)
    in_graph: bool = False
    slot: int | None = None  # the backend's factor slot while in_graph
    dirty: bool = False  # observations changed since the factor in the graph was built
    point_W: np.ndarray | None = None  # last valid triangulation, world frame
    rejected: int = 0  # observations removed by the outlier gate
    ended: bool = False
    landmark: int | None = None  # key of its explicit landmark, once it has one
    obs_slots: dict[int, int] = field(default_factory=dict)  # keyframe -> projection slot
    # the smart factor in the graph, while it holds the first ``factor_len`` observations
    # exactly (so new ones can be added to it in place); None once any was removed
    factor: Any = None
    factor_len: int = 0

    def __len__(self) -> int:
        return len(self.keyframes)

    def add(self, kf: int, xy: np.ndarray, uv: np.ndarray) -> None:
        self.keyframes.append(kf)
        self.xy.append(xy)
        self.uv.append(uv)
        self.dirty = True

    def remove_observation(self, kf: int) -> None:
        i = self.keyframes.index(kf)
        del self.keyframes[i], self.xy[i], self.uv[i]
        self.rejected += 1
        self.dirty = True
        self.factor = None

    def restart(self) -> None:
        """Forget every observation: its factor went into a marginalization prior, which
        now holds that information. Only observations made from now on may feed a new
        factor, so nothing is counted twice."""
        self.keyframes, self.xy, self.uv = [], [], []
        self.in_graph, self.slot, self.dirty = False, None, False
        self.landmark, self.obs_slots = None, {}
        self.factor = None

    def keep_keyframes(self, keep: set[int] | frozenset[int]) -> None:
        """Drop observations of keyframes that left the window (track not in the graph)."""
        if any(kf not in keep for kf in self.keyframes):
            kept = [i for i, kf in enumerate(self.keyframes) if kf in keep]
            self.keyframes = [self.keyframes[i] for i in kept]
            self.xy = [self.xy[i] for i in kept]
            self.uv = [self.uv[i] for i in kept]

    def forget(self, keyframes: set[int]) -> None:
        """Drop the observations of ``keyframes`` (leaving the window) from the track and
        its factor, which must then be rebuilt."""
        if any(kf in keyframes for kf in self.keyframes):
            self.keep_keyframes({kf for kf in self.keyframes if kf not in keyframes})
            self.dirty = True
            self.factor = None

    def keep_newest(self, count: int) -> None:
        """Bound the track length: older observations are dropped from its factor."""
        if len(self.keyframes) > count:
            del self.keyframes[:-count], self.xy[:-count], self.uv[:-count]
            self.dirty = True
            self.factor = None


class TrackManager:
    """All live tracks, keyed by id, and which of them are in the graph."""

    def __init__(self, max_observations: int) -> None:
        self.tracks: dict[int, Track] = {}
        self.max_observations = max_observations

    def observe_keyframe(self, kf: int, frame: FeatureFrame, uv: np.ndarray,
                         selected: np.ndarray) -> list[Track]:
        """Record the selected features of a keyframe (``uv``: their pixels); tracks not
        seen end.

        Returns the tracks that ended in this frame, so the caller can stop feeding them.
        """
        seen = set()
        for i in np.flatnonzero(selected):
            tid = int(frame.ids[i])
            track = self.tracks.get(tid)
            if track is None:
                track = self.tracks[tid] = Track(tid)
            track.add(kf, frame.xy[i], uv[i])
            track.keep_newest(self.max_observations)
            seen.add(tid)
        present = set(int(t) for t in frame.ids)
        ended = [t for tid, t in self.tracks.items() if tid not in present]
        for track in ended:
            track.ended = True
            del self.tracks[track.track_id]
        return ended

    def select(self, frame: FeatureFrame, max_features: int) -> np.ndarray:
        """Which features of a keyframe to use, at most ``max_features`` of them.

        Tracks already in the graph come first (they are the ones constraining the
        poses), then the longest tracks (most likely to gain parallax), then new ones.
        """
        n = len(frame)
        if n <= max_features:
            return np.ones(n, dtype=bool)
        score = np.zeros(n)
        for i, tid in enumerate(frame.ids):
            track = self.tracks.get(int(tid))
            if track is not None:
                score[i] = len(track) + (1e6 if track.in_graph else 0.0)
        order = np.argsort(-score, kind="stable")
        chosen = np.zeros(n, dtype=bool)
        chosen[order[:max_features]] = True
        return chosen

    def in_graph(self) -> list[Track]:
        return [t for t in self.tracks.values() if t.in_graph]

    def clear(self) -> None:
        self.tracks.clear()
