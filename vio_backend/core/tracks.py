"""Feature tracks as the estimator sees them: observations at keyframes only.

The front-end reports every image; the back-end keeps one observation per keyframe and
camera per track (the smart factor of a track holds these): one per keyframe with one
camera, up to two with a stereo rig, whose front-end reports a point matched left-right
under one id in both cameras. A track id never reappears once it ends, so a track that is
not seen in an image is finished.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .types import FeatureFrame

Views = tuple[tuple[int, int], ...]  # the (keyframe, camera) observations of one factor


@dataclass
class Track:
    """One physical point's observations at keyframe indices, each by camera ``cams[i]``
    of the rig (all 0 with one camera; a keyframe's cam0 observation comes before its
    cam1 one): normalized coordinates ``xy`` (for parallax) and the same points as
    ideal-pinhole pixels ``uv`` (the smart factor's measurements), converted once when
    observed."""

    track_id: int
    keyframes: list[int] = field(default_factory=list)
    xy: list[np.ndarray] = field(default_factory=list)
    uv: list[np.ndarray] = field(default_factory=list)
    cams: list[int] = field(default_factory=list)
    in_graph: bool = False
    slot: int | None = None  # the backend's factor slot while in_graph
    dirty: bool = False  # observations changed since the factor in the graph was built
    point_W: np.ndarray | None = None  # last valid triangulation, world frame
    rejected: int = 0  # observations removed by the outlier gate
    ended: bool = False
    landmark: int | None = None  # key of its explicit landmark, once it has one
    # (keyframe, camera) -> slot of that observation's projection factor (landmark tracks)
    obs_slots: dict[tuple[int, int], int] = field(default_factory=dict)
    # the smart factor in the graph, while it holds the first ``factor_len`` observations
    # exactly (so new ones can be added to it in place); None once any was removed
    factor: Any = None
    factor_len: int = 0

    def __post_init__(self) -> None:
        if not self.cams and self.keyframes:
            self.cams = [0] * len(self.keyframes)

    def __len__(self) -> int:
        return len(self.keyframes)

    def views(self) -> list[tuple[int, int]]:
        """(keyframe, camera) of each observation."""
        return list(zip(self.keyframes, self.cams))

    def is_stereo(self) -> bool:
        """Whether some keyframe saw the point with two cameras (it triangulates there)."""
        return len(set(self.keyframes)) < len(self.keyframes)

    def add(self, kf: int, xy: np.ndarray, uv: np.ndarray, cam: int = 0) -> None:
        self.keyframes.append(kf)
        self.xy.append(xy)
        self.uv.append(uv)
        self.cams.append(cam)
        self.dirty = True

    def remove_observation(self, i: int) -> None:
        """Drop observation ``i`` (an outlier)."""
        del self.keyframes[i], self.xy[i], self.uv[i], self.cams[i]
        self.rejected += 1
        self.dirty = True
        self.factor = None

    def restart(self) -> None:
        """Forget every observation: its factor went into a marginalization prior, which
        now holds that information. Only observations made from now on may feed a new
        factor, so nothing is counted twice."""
        self.keyframes, self.xy, self.uv, self.cams = [], [], [], []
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
            self.cams = [self.cams[i] for i in kept]

    def forget(self, keyframes: set[int]) -> None:
        """Drop the observations of ``keyframes`` (leaving the window) from the track and
        its factor, which must then be rebuilt."""
        if any(kf in keyframes for kf in self.keyframes):
            self.keep_keyframes({kf for kf in self.keyframes if kf not in keyframes})
            self.dirty = True
            self.factor = None

    def keep_newest(self, count: int) -> None:
        """Bound the track length to its newest ``count`` keyframes: older observations
        are dropped from its factor."""
        if len(self.keyframes) > count:
            first = len(self.keyframes) - count
            if self.is_stereo():  # keep both cameras of the oldest keyframe kept
                distinct = sorted(set(self.keyframes))
                if len(distinct) <= count:
                    return
                first = self.keyframes.index(distinct[-count])
            if first > 0:
                del self.keyframes[:first], self.xy[:first], self.uv[:first], self.cams[:first]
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
        cams = frame.camera_ids
        for i in _cam0_first(frame, np.flatnonzero(selected)):
            tid = int(frame.ids[i])
            track = self.tracks.get(tid)
            if track is None:
                track = self.tracks[tid] = Track(tid)
            track.add(kf, frame.xy[i], uv[i], int(cams[i]))
            track.keep_newest(self.max_observations)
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
        ids = np.asarray(frame.ids)
        unique, first, row_of = np.unique(ids, return_index=True, return_inverse=True)
        if len(unique) <= max_features:
            return np.ones(n, dtype=bool)
        # one score per track, in the order of its first row (a stereo frame has up to
        # two rows per track, and max_features counts tracks)
        order_first = np.argsort(first, kind="stable")
        score = np.zeros(len(unique))
        for j in order_first:
            track = self.tracks.get(int(unique[j]))
            if track is not None:
                score[j] = len(track) + (1e6 if track.in_graph else 0.0)
        ranked = order_first[np.argsort(-score[order_first], kind="stable")]
        chosen_tracks = np.zeros(len(unique), dtype=bool)
        chosen_tracks[ranked[:max_features]] = True
        return chosen_tracks[np.ravel(row_of)]

    def in_graph(self) -> list[Track]:
        return [t for t in self.tracks.values() if t.in_graph]

    def clear(self) -> None:
        self.tracks.clear()


def _cam0_first(frame: FeatureFrame, rows: np.ndarray) -> np.ndarray:
    """``rows`` ordered so that a track's cam0 row comes before its cam1 row (a track's
    observations are kept in keyframe order, then camera order)."""
    cams = np.asarray(frame.camera_ids)[rows]
    if not cams.any():
        return rows
    return rows[np.argsort(cams, kind="stable")]
