"""The vision side of the graph: which factor each feature track feeds, and the gates.

The estimator owns the states and the IMU chain; this part decides, at every keyframe,
which smart factors join, are rebuilt (the old one removed by slot in the same update) or
leave; when a smart factor becomes an explicit landmark before a fixed-lag window
marginalizes its oldest keyframe ('landmark' edge policy); which tracks start afresh
because their factor was folded into the window's prior; and which observations the
outlier gates refuse before a solve (against the prediction) and after it (against the
solution). The backend is passed in, since a recovery replaces it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from .config import Config
from .keys import symbol_chr, symbol_index
from .smart_factors import Cameras, SmartFactorBuilder
from .tracks import Track, TrackManager, Views
from .triangulation import BEHIND_CAMERA, OUTLIER, VALID
from .types import EstimatorStats, FeatureFrame

# A new observation of a triangulated track is refused before the solve when it is this
# many times beyond the gate: the IMU-predicted pose is less certain than a solved one.
# 2 (8 σ at the default gate) rather than 3: outliers that get into a solve bend it until
# the post-solve gate removes them (bundled cut, 10 % outliers, 4 seeds: 1.56x clean at
# worst with 3, 1.43x with 2), and a 0.1-0.3 s IMU prediction is good to a few pixels
# (V1_02, fast real-IMU flight: the same ATE; the fixed-lag yaw ratio of test_fixed_lag,
# seeds 1-4, 0.30-0.54 against 0.35-0.58, inside its run-to-run spread).
PREDICTION_GATE_FACTOR = 2.0
# Two features of one image this close (ideal-pinhole pixels) are one spot under two ids:
# front-ends keep features 10-30 px apart, and two trackers on one corner settle closer.
DUPLICATE_PX = 1.0

_NO_IMAGE = (np.zeros(0, dtype=np.int64), np.zeros((0, 2)))


@dataclass
class TrackChanges:
    """The vision side of one update: factor slots to remove; (track, views) of every
    factor appended to the update's graph (views None for a smart factor, else the
    (keyframe, camera) observations the landmark factor holds: one, or a stereo pair's
    two); and the tracks whose factor in the graph was grown in place, with its new
    keys."""

    remove: list[int]
    added: list[tuple[Track, Views | None]]
    grown: list[tuple[Track, list[int]]]

    def affected(self) -> dict[int, list[int]]:
        """Slot -> new keys of the factors grown in place."""
        return {track.slot: keys for track, keys in self.grown}

    def tracks(self) -> list[Track]:
        """Every track whose factors changed, once."""
        touched = [t for t, _ in self.added] + [t for t, _ in self.grown]
        return list({id(t): t for t in touched}.values())


class TrackFactors:
    """The tracks, the smart-factor builder, and the slots to remove at the next update."""

    def __init__(self, cfg: Config, stats: EstimatorStats) -> None:
        self.cfg = cfg
        self.stats = stats
        self.tracks = TrackManager(cfg["tracks.max_observations"])
        self.smart = SmartFactorBuilder(cfg)
        self.remove_next: list[int] = []  # factors the gates took out, removed next update
        # observations of landmark tracks that lost their factor with a stereo partner the
        # gate took out: each gets a projection factor of its own at the next update
        self.readd_next: list[tuple[Track, tuple[int, int]]] = []
        # tracks that ended with factors still in the window: a smart one still becomes a
        # landmark before its oldest keyframe leaves (see ``_to_promote``)
        self.ended: list[Track] = []
        self.max_features = cfg["tracks.max_features"]  # lowered by a host that lags
        self._landmarks = 0  # landmarks made, for their keys
        # the last image watched: its ids and pixels, and each row's motion into it [px]
        self._previous: tuple[np.ndarray, np.ndarray] = _NO_IMAGE
        self._moved: tuple[int | None, np.ndarray] = (None, np.zeros(0))

    def clear(self) -> None:
        """Forget every track (a new graph: their keyframes are gone)."""
        self.tracks.clear()
        self.remove_next = []
        self.readd_next = []
        self.ended = []
        self._previous, self._moved = _NO_IMAGE, (None, np.zeros(0))

    def observe(self, k: int, frame: FeatureFrame,
                pose: gtsam.Pose3 | None = None) -> list[Track]:
        """Add keyframe ``k``'s observations of the selected tracks (every camera's rows),
        first refusing those far off their triangulated point when ``pose`` (the
        prediction) is given; returns the tracks that ended. Of two tracks on one spot of
        cam0's image only one is observed (see ``_distinct``); the other ends here, and
        its id, if still reported later, starts a new track: the old observations and the
        new ones are of two points."""
        uv = self.smart.pixels(frame.xy)
        keep = self._distinct(frame, uv, pose)
        if not keep.all():
            frame, uv = frame.subset(keep), uv[keep]
        selected = self.tracks.select(frame, self.max_features)
        if pose is not None:
            self.gate_predicted(frame, uv, selected, pose)
        return self.tracks.observe_keyframe(k, frame, uv, selected)

    def watch(self, frame: FeatureFrame) -> None:
        """Every image: remember where each track was in cam0, and how far it moved since
        the image before (what tells a tracker that jumped from one that followed)."""
        frame = frame.camera(0)
        ids = np.asarray(frame.ids, dtype=np.int64)
        uv = self.smart.pixels(frame.xy)
        moved = np.full(len(ids), np.inf)
        before_ids, before_uv = self._previous
        if len(before_ids) and len(ids):
            order = np.argsort(before_ids)
            at = order[np.minimum(np.searchsorted(before_ids, ids, sorter=order),
                                  len(order) - 1)]
            seen = before_ids[at] == ids
            moved[seen] = np.linalg.norm(uv[seen] - before_uv[at[seen]], axis=1)
        self._moved = (frame.t_ns, moved)
        self._previous = (ids, uv)

    def _distinct(self, frame: FeatureFrame, uv: np.ndarray,
                  pose: gtsam.Pose3 | None) -> np.ndarray:
        """The features to keep when two tracks report one spot (within
        ``DUPLICATE_PX``): a tracker slid onto a feature another track follows. Of each
        such pair the one kept is the nearer to where it should be: for a triangulated
        track, its point seen from the predicted ``pose``; otherwise where it was in the
        previous image (a tracker that jumped moved more than one that followed). The same
        point under two ids would count its measurements twice. Pairs are looked for in
        cam0's image; a track left out there loses its other cameras' rows too (a stereo
        front-end matches cam0's features into cam1)."""
        cams = np.asarray(frame.camera_ids)
        if cams.any():
            return self._distinct_stereo(frame, uv, pose, cams)
        n = len(frame)
        keep = np.ones(n, dtype=bool)
        if n < 2:
            return keep
        close = _close_pairs(uv, DUPLICATE_PX)
        if not len(close):
            return keep
        ids = frame.ids.astype(np.int64).tolist()
        watched_ns, moved = self._moved
        score = moved.copy() if watched_ns == frame.t_ns and len(moved) == n else np.full(
            n, np.inf)
        tracks = [self.tracks.tracks.get(t) for t in ids]
        rows = [i for i, t in enumerate(tracks) if t is not None and t.point_W is not None]
        if pose is not None and rows:
            R_WC, p_WC = self.smart.camera_poses([pose])
            score[rows] = self.smart.whitened_errors(
                np.array([tracks[i].point_W for i in rows]),
                np.repeat(R_WC, len(rows), 0), np.repeat(p_WC, len(rows), 0),
                uv[rows]) * self.cfg["camera.pixel_sigma"]
        for i, j in close:
            if keep[i] and keep[j]:
                keep[j if (score[j], ids[j]) > (score[i], ids[i]) else i] = False
        self.stats.features_duplicate += int(n - keep.sum())
        return keep

    def _distinct_stereo(self, frame: FeatureFrame, uv: np.ndarray,
                         pose: gtsam.Pose3 | None, cams: np.ndarray) -> np.ndarray:
        """``_distinct`` on cam0's rows, then every row of a track left out there."""
        cam0 = cams == 0
        kept0 = self._distinct(frame.subset(cam0), uv[cam0], pose)
        dropped = np.asarray(frame.ids)[cam0][~kept0]
        return ~np.isin(np.asarray(frame.ids), dropped)

    @staticmethod
    def record_slots(added: list[tuple[Track, Views | None]], slots: list[int]) -> None:
        """Store the slots the backend gave the factors ``changes`` appended."""
        for (track, views), slot in zip(added, slots):
            if views is None:
                track.slot = slot
            else:
                for view in views:
                    track.obs_slots[view] = slot
            track.in_graph, track.dirty = True, False

    def points_seen(self, frame: FeatureFrame) -> tuple[np.ndarray, np.ndarray]:
        """Triangulated points of the tracks ``frame`` (cam0's rows) sees (N x 3) and their
        normalized image coordinates in it (N x 2)."""
        points, xy = [], []
        for i, feature in enumerate(frame.ids):
            if frame.camera_ids[i] != 0:
                continue
            track = self.tracks.tracks.get(int(feature))
            if track is not None and track.point_W is not None:
                points.append(track.point_W)
                xy.append(frame.xy[i])
        return np.asarray(points).reshape(-1, 3), np.asarray(xy).reshape(-1, 2)

    def changes(self, backend: Any, k: int, t_ns: int, ended: list[Track],
                predicted: gtsam.Pose3, factors: gtsam.NonlinearFactorGraph,
                values: gtsam.Values, stamps: dict[int, float],
                lower_parallax: bool = False) -> TrackChanges:
        """What the next update changes on the vision side (see ``TrackChanges``).

        A smart track in the graph whose factor only lacks new observations gets them added
        to that factor in place where the backend allows it (``grows_factors_in_place``: the
        fixed-lag window, which linearizes every factor at every solve), and the update is
        told the factor's new keys. Otherwise, and for a track that lost an observation (an
        outlier, or the oldest beyond ``tracks.max_observations``), the factor is rebuilt
        and the old one goes by slot in the same update. Other tracks join once
        ``_ready_to_join`` (with a lower parallax when the graph starves and
        ``lower_parallax`` allows it, see there). In a fixed-lag window with the
        'landmark' edge policy, a smart track about to lose its oldest keyframe to
        marginalization becomes an explicit landmark first (see ``_to_landmark``); a
        landmark track then gets one projection factor per new observation. A track that
        ended keeps its factors, and is still turned into a landmark while its smart factor
        is in the window.
        """
        in_window = _window_keyframes(backend, k)
        leaving = self._leaving_keyframes(backend, t_ns)
        in_place = getattr(backend, "grows_factors_in_place", False)
        remove = list(self.remove_next)
        added: list[tuple[Track, Views | None]] = []
        grown: list[tuple[Track, list[int]]] = []
        if in_window is None:  # iSAM2 keeps an ended track's factor for good: the track
            # matters only while the post-solve gate may still change it (dirty)
            self.ended = [t for t in self.ended if t.in_graph and t.dirty]
        else:  # a window needs every one with factors in it
            self.ended = [t for t in self.ended if t.in_graph or t.landmark is not None]
        self.ended += [t for t in ended if t.in_graph]
        tracks = self.ended + list(self.tracks.tracks.values())
        # a track joins without the observations of keyframes leaving in this update: a
        # smart factor folded into the prior would put all its poses there (see _to_promote)
        staying = None if in_window is None else in_window - leaving
        candidates = []
        for track in tracks:
            if track.landmark is None and not track.in_graph:
                if staying is not None:
                    track.keep_keyframes(staying)
                if not track.ended and (len(track) >= self.cfg["tracks.min_observations"]
                                        or track.is_stereo()):
                    candidates.append(track)
        live = None
        if lower_parallax:
            live = sum(1 for t in self.tracks.tracks.values()
                       if t.in_graph or t.landmark is not None)
        joining = self._ready_to_join(backend, candidates, k, predicted, live)
        promoted = self._to_promote(backend, tracks, leaving)
        for track in tracks:
            if track.landmark is not None:
                new = [i for i in range(len(track)) if track.keyframes[i] == k
                       and (k, track.cams[i]) not in track.obs_slots] if (
                    track.keyframes and track.keyframes[-1] == k) else []
                if new:
                    for factor, views in self.smart.landmark_factors(track, new,
                                                                     track.landmark):
                        factors.add(factor)
                        added.append((track, views))
                    stamps[track.landmark] = t_ns * 1e-9
            elif track.in_graph:
                if id(track) in promoted:
                    remove.append(track.slot)
                    # a live track may be seen again (a dropped frame, a blackout's end),
                    # so its landmark stays a lag long; an ended one leaves with its
                    # newest keyframe
                    stamp = (backend.timestamp(X(track.keyframes[-1])) if track.ended
                             else t_ns * 1e-9)
                    added += self._to_landmark(track, factors, values, stamps, stamp)
                elif leaving & set(track.keyframes):  # no landmark: it loses those instead
                    track.forget(leaving)
                    self._rebuild(track, remove, factors, added)
                elif track.dirty and in_place and track.factor is not None:
                    new = slice(track.factor_len, None)
                    keys = list(dict.fromkeys(X(kf) for kf in track.keyframes[new]))
                    self.smart.grow(track.factor, track.uv[new], track.keyframes[new],
                                    track.cams[new])
                    track.factor_len, track.dirty = len(track), False
                    grown.append((track, keys))
                elif track.dirty:
                    self._rebuild(track, remove, factors, added)
            elif id(track) in joining:
                self._add_smart(track, factors, added)
        added += self._readd(factors, in_window)
        return TrackChanges(remove, added, grown)

    def _readd(self, factors: gtsam.NonlinearFactorGraph,
               in_window: set[int] | None) -> list[tuple[Track, Views | None]]:
        """A projection factor for each observation whose stereo factor the post-solve gate
        took out for its partner's sake (``readd_next``), while its landmark and keyframe
        are still in the window."""
        added: list[tuple[Track, Views | None]] = []
        for track, view in self.readd_next:
            views = track.views()
            if (track.landmark is None or view in track.obs_slots or view not in views
                    or in_window is None or view[0] not in in_window):
                continue
            factors.add(self.smart.projection(track, views.index(view), track.landmark))
            added.append((track, (view,)))
        self.readd_next = []
        return added

    def _to_promote(self, backend: Any, tracks: list[Track], leaving: set[int]) -> set[int]:
        """The ids of the smart tracks that become landmarks in this update: those about to
        lose a keyframe to marginalization, and those holding more than
        ``fixed_lag.max_smart_observations``, with a point, the longest first, while the
        window holds fewer than ``fixed_lag.max_landmarks``. The others lose the
        observations of the leaving keyframes, so no smart factor is folded into the prior.
        A long smart factor is dear: its linearization gets steeply dearer past about 22
        observations (a dense Schur complement over all of them), and a stereo track
        reaches that in half the keyframes; a landmark's projection factors cost each
        observation alone.

        Tracks that ended are converted too: folding a smart factor puts every pose it
        touches into the prior's separator, and FEJ then holds those poses, some only a
        few keyframes old, at their first estimate in every factor; a landmark puts only
        its point there. Every landmark joins the prior's dense block, though: the bound
        keeps a keyframe's cost bounded on long tracks."""
        if getattr(backend, "leaving_keys", None) is None or (
                self.cfg["fixed_lag.edge_policy"] != "landmark"):
            return set()
        longest = self.cfg["fixed_lag.max_smart_observations"]
        due = [t for t in tracks if t.in_graph and t.landmark is None and t.point_W is not None
               and (len(t) > longest or leaving & set(t.keyframes))]
        if not due:
            return set()
        held = sum(1 for key in backend.window_keys if symbol_chr(key) == "l")
        room = max(self.cfg["fixed_lag.max_landmarks"] - held, 0)
        due.sort(key=len, reverse=True)
        return {id(t) for t in due[:room]}

    def _rebuild(self, track: Track, remove: list[int], factors: gtsam.NonlinearFactorGraph,
                 added: list[tuple[Track, Views | None]]) -> None:
        """Replace a track's smart factor by one over its observations now (its slot goes
        in the same update); with fewer than two left it leaves the graph."""
        remove.append(track.slot)
        if len(track) >= 2:
            self._add_smart(track, factors, added)
        else:
            track.in_graph, track.slot = False, None

    def _add_smart(self, track: Track, factors: gtsam.NonlinearFactorGraph,
                   added: list[tuple[Track, Views | None]]) -> None:
        track.factor = self.smart.build(track)
        track.factor_len = len(track)
        factors.add(track.factor)
        added.append((track, None))

    def _to_landmark(self, track: Track, factors: gtsam.NonlinearFactorGraph,
                     values: gtsam.Values, stamps: dict[int, float],
                     stamp_s: float) -> list[tuple[Track, Views | None]]:
        """Replace a smart factor by an explicit landmark and one projection factor per
        observation (one stereo factor per keyframe for a pair, see
        ``SmartFactorBuilder.landmark_factors``), before its oldest keyframe is
        marginalized. The marginalization then keeps the landmark in the prior's
        separator, so later observations of the same point still link to the old ones; a
        smart factor would be folded with its point and the track would have to start
        again. ``stamp_s`` says when the landmark
        leaves the window (see ``changes``)."""
        # a key of its own: a track id can come back (``_distinct`` ends a track whose id
        # the front-end still reports) while the old track's landmark is in the window
        key = gtsam.symbol("l", self._landmarks)
        self._landmarks += 1
        values.insert(key, gtsam.Point3(*track.point_W))
        stamps[key] = stamp_s
        track.landmark, track.slot, track.factor = key, None, None
        added: list[tuple[Track, Views | None]] = []
        for factor, views in self.smart.landmark_factors(track, list(range(len(track))), key):
            factors.add(factor)
            added.append((track, views))
        self.stats.tracks_to_landmarks += 1
        return added

    def _leaving_keyframes(self, backend: Any, t_ns: int) -> set[int]:
        """Keyframes the window marginalizes in this update (landmark edge policy only)."""
        leaving_keys = getattr(backend, "leaving_keys", None)
        if leaving_keys is None or self.cfg["fixed_lag.edge_policy"] != "landmark":
            return set()
        return {symbol_index(key) for key in leaving_keys(t_ns * 1e-9)
                if symbol_chr(key) == "x"}

    def restart_folded(self, backend: Any, touched: list[Track]) -> None:
        """Tracks whose factor a fixed-lag window folded into its prior start afresh
        (``touched``: the tracks of this update, ended ones included)."""
        folded = getattr(backend, "folded_slots", None)
        if folded is None:
            return
        estimate = backend.estimate
        tracks = [*self.tracks.tracks.values(), *self.ended, *touched]
        for track in {id(t): t for t in tracks}.values():
            if track.landmark is not None:
                for view in [v for v, slot in track.obs_slots.items() if slot in folded]:
                    del track.obs_slots[view]  # that observation now lives in the prior
                if not estimate.exists(track.landmark):  # the landmark itself left
                    track.restart()
                    self.stats.tracks_restarted += 1
            elif track.in_graph and track.slot in folded:
                track.restart()
                self.stats.tracks_restarted += 1

    def _ready_to_join(self, backend: Any, candidates: list[Track], k: int,
                       predicted: gtsam.Pose3, live: int | None = None) -> set[int]:
        """The ids of the candidates (tracks with enough observations) that join: a valid
        triangulation with every observation inside the gate (else the worst one is
        dropped and the track waits), and enough parallax.

        ``live``: the live tracks already in the graph (None: no lower parallax). In a
        hover a front-end's tracks end before they span a degree (a fixed-lag window holds
        only its last seconds of one), so none joins and the state drifts on the IMU alone
        for seconds (up to 4 m ATE in 30 s with 120 tracks per image, and up to 11 m with
        iSAM2 and 20). Below ``tracks.starved_below`` live tracks, the candidates with
        the most parallax down to ``tracks.starved_min_parallax_deg`` join, as many as the
        shortfall."""
        if not candidates:
            return set()
        estimate = backend.estimate
        cameras = self.smart.cameras(estimate, {kf for t in candidates for kf in t.keyframes
                                                if kf != k})
        cameras.update(self.smart.cameras(_pose_values(k, predicted), [k]))
        found = self.smart.reprojections(candidates, cameras)
        gate = self.cfg["tracks.outlier_gate_sigma"]
        self._repair(candidates, found.status, cameras, gate)
        valid = found.status == VALID
        worst, error = found.worst()
        for i in np.flatnonzero(valid & (error > gate)):
            self._reject(candidates[i], int(worst[i]))
        # a point next to the cameras is a degenerate triangulation (tiny baseline with a
        # wrong observation), whatever angle it subtends
        sound = valid & (error <= gate) & (found.min_range_m >= self.cfg["tracks.min_range_m"])
        ready = sound & (found.parallax_deg >= self.cfg["tracks.min_parallax_deg"])
        short = 0 if live is None else self.cfg["tracks.starved_below"] - live - int(ready.sum())
        if short > 0:
            low = np.flatnonzero(sound & ~ready & (found.parallax_deg
                                                  >= self.cfg["tracks.starved_min_parallax_deg"]))
            low = low[np.argsort(-found.parallax_deg[low], kind="stable")][:short]
            ready[low] = True
            self.stats.tracks_low_parallax += len(low)
        return {id(candidates[i]) for i in np.flatnonzero(ready)}

    def gate_predicted(self, frame: FeatureFrame, uv: np.ndarray, selected: np.ndarray,
                       pose: gtsam.Pose3) -> None:
        """Refuse new observations that are far off their track's triangulated point."""
        gate = self.cfg["tracks.outlier_gate_sigma"] * PREDICTION_GATE_FACTOR
        rows, points = [], []
        for i in np.flatnonzero(selected):
            track = self.tracks.tracks.get(int(frame.ids[i]))
            if track is not None and track.point_W is not None:
                rows.append(i)
                points.append(track.point_W)
        if not rows:
            return
        cams = np.asarray(frame.camera_ids)[rows]
        # each camera of the rig at the pose, then one per row
        R_WC, p_WC = (np.concatenate(a) for a in zip(
            *(self.smart.camera_poses([pose], cam) for cam in range(self.smart.num_cameras))))
        R_WC, p_WC = R_WC[cams], p_WC[cams]
        errors = self.smart.whitened_errors(np.array(points), R_WC, p_WC, uv[rows])
        refused = np.asarray(rows)[errors > gate]
        selected[refused] = False
        self.stats.outliers_rejected += len(refused)

    def gate_solved(self, backend: Any, tracks: list[Track]) -> None:
        """After the solve: drop each track's worst observation beyond the gate, times
        ``tracks.solved_gate_factor``. Above 1 that is hysteresis: with one gate for both,
        observations accepted near it are dropped by the next solve's small change (and
        then the estimate moves again), one discrete decision feeding the next.

        The track is marked dirty, so the next update replaces its factor; a track left
        with fewer than two observations is removed from the graph.
        """
        gate = self.cfg["tracks.outlier_gate_sigma"] * self.cfg["tracks.solved_gate_factor"]
        estimate = backend.estimate
        self._gate_landmarks([t for t in tracks if t.landmark is not None], estimate, gate)
        smart = [t for t in tracks if t.landmark is None]
        if not smart:
            return
        cameras = self.smart.cameras(estimate, {kf for t in smart for kf in t.keyframes})
        found = self.smart.reprojections(smart, cameras, parallax=False)
        self._repair(smart, found.status, cameras, gate)
        valid = found.status == VALID
        worst, error = found.worst()
        for i in np.flatnonzero(valid):
            smart[i].point_W = found.points_W[i]
        for i in np.flatnonzero(valid & (error > gate)):
            self._reject(smart[i], int(worst[i]))

    def _reject(self, track: Track, i: int) -> None:
        """Drop observation ``i`` of ``track`` as an outlier; a track in the graph left with
        fewer than two observations leaves it."""
        track.remove_observation(i)
        track.point_W = None
        self.stats.outliers_rejected += 1
        if track.in_graph and len(track) < 2:
            self.remove_next.append(track.slot)
            track.in_graph, track.slot = False, None

    def _repair(self, tracks: list[Track], status: np.ndarray,
                cameras: Cameras, gate: float) -> None:
        """Tracks whose triangulation failed on their own observations: an outlier past the
        smart factor's rejection threshold, or a point dragged behind a camera. Their
        factors are inactive (GTSAM zeroes an invalid smart factor), so they constrain
        nothing until fixed: the observation that explains the failure goes
        (``leave_one_out``). A track that no single observation explains (two points under
        one id: the front-end switched points, or several outliers) is cut to its newest
        observation, which starts it over. Behind-camera tracks with no culprit are left
        alone: a distant point seen with little parallax triangulates behind the cameras
        until its baseline grows."""
        broken = [i for i, code in enumerate(status) if code in (OUTLIER, BEHIND_CAMERA)]
        if not broken:
            return
        culprits = self.smart.culprits([tracks[i] for i in broken], cameras, gate)
        for i, culprit in zip(broken, culprits):
            track = tracks[i]
            if culprit >= 0:
                self._reject(track, int(culprit))
            elif status[i] == OUTLIER:
                self._cut(track)

    def _cut(self, track: Track) -> None:
        """Start ``track`` over from its newest observation (its factor, inactive, leaves)."""
        if track.in_graph:
            self.remove_next.append(track.slot)
            track.in_graph, track.slot = False, None
        track.keep_newest(1)
        track.point_W = None
        self.stats.tracks_cut += 1

    def _gate_landmarks(self, tracks: list[Track], estimate: gtsam.Values,
                        gate: float) -> None:
        """The same gate for landmark tracks: each one's worst observation still in the
        window loses its projection factor at the next update. All observations are
        checked in one batch (a dozen landmarks each keyframe). An observation that shared
        a stereo factor with the one refused keeps its information: the factor goes, and
        the next update gives it a projection factor of its own."""
        checked = []  # (track, indices of its observations still in the window)
        for track in tracks:
            if estimate.exists(track.landmark):
                track.point_W = np.asarray(estimate.atPoint3(track.landmark))
                slots = track.obs_slots
                rows = [i for i, view in enumerate(zip(track.keyframes, track.cams))
                        if view in slots]
                if rows:
                    checked.append((track, rows))
        if not checked:
            return
        keyframes = [t.keyframes[i] for t, rows in checked for i in rows]
        cams = np.array([t.cams[i] for t, rows in checked for i in rows])
        kfs = sorted(set(keyframes))
        at = {kf: j for j, kf in enumerate(kfs)}
        poses = [estimate.atPose3(X(kf)) for kf in kfs]
        # (camera, keyframe) -> that camera's rotation and position, one stack per camera
        R_all, p_all = (np.stack(a) for a in zip(
            *(self.smart.camera_poses(poses, cam) for cam in range(self.smart.num_cameras))))
        index = np.array([at[kf] for kf in keyframes])
        points = np.repeat([t.point_W for t, _ in checked], [len(r) for _, r in checked], axis=0)
        uv = np.array([t.uv[i] for t, rows in checked for i in rows])
        errors = self.smart.whitened_errors(points, R_all[cams, index], p_all[cams, index], uv)
        starts = np.cumsum([0] + [len(rows) for _, rows in checked[:-1]])
        for n in np.flatnonzero(np.maximum.reduceat(errors, starts) > gate):
            track, rows = checked[n]
            i = rows[int(np.argmax(errors[starts[n]:starts[n] + len(rows)]))]
            slot = track.obs_slots.pop((track.keyframes[i], track.cams[i]))
            self.remove_next.append(slot)
            partners = [view for view, other in track.obs_slots.items() if other == slot]
            for view in partners:
                del track.obs_slots[view]
                self.readd_next.append((track, view))
            track.remove_observation(i)
            self.stats.outliers_rejected += 1


def _close_pairs(uv: np.ndarray, radius: float) -> np.ndarray:
    """Row pairs (i < j, in row-major order) of the pixels ``uv`` at most ``radius``
    apart: sorted along u, only neighbours within ``radius`` in u are compared (an image's
    features are rarely that close, so this is about linear in their number)."""
    n = len(uv)
    order = np.argsort(uv[:, 0], kind="stable")
    u = uv[order, 0]
    span = np.searchsorted(u, u + radius, side="right") - np.arange(n) - 1
    if n < 2 or span.max() <= 0:
        return np.zeros((0, 2), dtype=int)
    first = np.repeat(np.arange(n), span)
    second = first + 1 + np.arange(len(first)) - np.repeat(np.cumsum(span) - span, span)
    a, b = order[first], order[second]
    near = np.sum((uv[a] - uv[b]) ** 2, axis=1) <= radius ** 2
    pairs = np.sort(np.stack([a[near], b[near]], axis=1), axis=1)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def _pose_values(k: int, pose: gtsam.Pose3) -> gtsam.Values:
    values = gtsam.Values()
    values.insert(X(k), pose)
    return values


def _window_keyframes(backend: Any, k: int) -> set[int] | None:
    """Keyframes whose pose is still in a fixed-lag window (None: iSAM2 keeps all)."""
    keys = getattr(backend, "window_keys", None)
    if keys is None:
        return None
    window = {symbol_index(key) for key in keys if symbol_chr(key) == "x"}
    window.add(k)
    return window
