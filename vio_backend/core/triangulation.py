"""Triangulation of many tracks at once, the way the smart factors triangulate.

The outlier gates triangulate every track in the graph after every solve, and every
candidate before it joins: about a hundred tracks per keyframe. One GTSAM factor per track
for that cost about 0.2 ms each, nearly all of it Python glue around a 4x4 SVD. Here the
same DLT runs over all observations of all tracks in a few array operations.

It is GTSAM's ``triangulateSafe`` with the settings of ``smart_factors.make_params``:
the homogeneous DLT on pixel measurements (rows u·P₃ − P₁ and v·P₃ − P₂ of each camera's
P = K [Rᵀ | −Rᵀc]), rank counted from the singular values above the rank tolerance, then
the far-point, cheirality and dynamic-outlier checks. The singular values come from the
eigenvalues of AᵀA, which can be summed per track; they are the same numbers as the SVD's
to the precision the thresholds need (``test_triangulation`` compares with GTSAM).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VALID, DEGENERATE, BEHIND_CAMERA, FAR_POINT, OUTLIER = range(5)
STATUS_NAMES = ("valid", "degenerate", "behind camera", "far point", "outlier")
MIN_DEPTH_M = 1e-3  # a point closer to the image plane than this is behind the camera


@dataclass(frozen=True)
class Observations:
    """Observations of several tracks, flattened and grouped by track: observation i of
    ``uv`` (ideal-pinhole pixels) was made by the camera at ``R_WC[i]``, ``p_WC[i]``, and
    track t owns observations ``starts[t]`` to ``starts[t + 1]``."""

    R_WC: np.ndarray  # (m, 3, 3)
    p_WC: np.ndarray  # (m, 3)
    uv: np.ndarray  # (m, 2)
    starts: np.ndarray  # (n + 1,), starts[0] = 0, starts[n] = m

    @property
    def num_tracks(self) -> int:
        return len(self.starts) - 1

    @property
    def owner(self) -> np.ndarray:
        """The track of each observation."""
        return np.repeat(np.arange(self.num_tracks), np.diff(self.starts))


@dataclass(frozen=True)
class Triangulated:
    """Per track: status code, point (NaN where not valid), triangulation angle [deg] and
    nearest camera distance [m]; per observation: |h(x) − z| / σ at that point."""

    status: np.ndarray  # (n,) int
    points_W: np.ndarray  # (n, 3)
    parallax_deg: np.ndarray  # (n,)
    min_range_m: np.ndarray  # (n,)
    whitened: np.ndarray  # (m,)
    starts: np.ndarray  # (n + 1,)

    def errors(self, t: int) -> np.ndarray:
        """The whitened errors of track ``t``'s observations."""
        return self.whitened[self.starts[t]:self.starts[t + 1]]

    def worst(self) -> tuple[np.ndarray, np.ndarray]:
        """Per track, the index within the track of its largest whitened error (the first
        of equal ones, as ``np.argmax``) and that error: the gates' question for every
        track at once. -1 and -inf for a track without observations, -1 and NaN for one
        with a NaN error (a track that is not valid)."""
        n = len(self.starts) - 1
        lengths = np.diff(self.starts)
        index, value = np.full(n, -1), np.full(n, -np.inf)
        nonempty = lengths > 0
        if not nonempty.any():
            return index, value
        value[nonempty] = np.maximum.reduceat(self.whitened, self.starts[:-1][nonempty])
        owner = np.repeat(np.arange(n), lengths)
        hits = np.flatnonzero(self.whitened == value[owner])
        if not len(hits):
            return index, value
        first = hits[np.r_[True, owner[hits][1:] != owner[hits][:-1]]]
        index[owner[first]] = first - self.starts[owner[first]]
        return index, value


def project(K: np.ndarray, R_WC: np.ndarray, p_WC: np.ndarray,
            points_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of the ideal pinhole and depths of ``points_W`` (m, 3), one per camera."""
    p_C = np.einsum("mji,mj->mi", R_WC, points_W - p_WC)
    depth = p_C[:, 2]
    safe = np.where(depth > MIN_DEPTH_M, depth, 1.0)
    uv = (p_C[:, :2] / safe[:, None]) @ K[:2, :2].T + K[:2, 2]
    return uv, depth


def whitened_errors(K: np.ndarray, sigma: float, R_WC: np.ndarray, p_WC: np.ndarray,
                    points_W: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """|h(x) − z| / σ of each observation; inf where the point is behind its camera."""
    predicted, depth = project(K, R_WC, p_WC, points_W)
    errors = np.hypot(*(predicted - uv).T) / sigma
    return np.where(depth > MIN_DEPTH_M, errors, np.inf)


def triangulate(obs: Observations, K: np.ndarray, sigma: float, rank_tolerance: float,
                max_distance_m: float, max_error_px: float,
                parallax: bool = True) -> Triangulated:
    """Triangulate every track of ``obs`` (see the module docstring for the checks).
    ``parallax``: also each track's triangulation angle (NaN without it; only the join
    check needs it, and over long tracks it is the costliest part)."""
    n, m = obs.num_tracks, len(obs.uv)
    starts = np.asarray(obs.starts)
    if n == 0 or m == 0:
        return Triangulated(np.zeros(n, int), np.full((n, 3), np.nan), np.zeros(n),
                            np.zeros(n), np.zeros(m), starts)
    R_CW = np.transpose(obs.R_WC, (0, 2, 1))
    P = K @ np.concatenate([R_CW, -R_CW @ obs.p_WC[:, :, None]], axis=2)  # (m, 3, 4)
    rows = np.stack([obs.uv[:, :1] * P[:, 2] - P[:, 0],
                     obs.uv[:, 1:] * P[:, 2] - P[:, 1]], axis=1)  # (m, 2, 4)
    AtA = np.einsum("mri,mrj->mij", rows, rows)
    lengths = np.diff(starts)
    nonempty = lengths > 0
    normal = np.zeros((n, 4, 4))
    normal[nonempty] = np.add.reduceat(AtA, starts[:-1][nonempty], axis=0)
    eigenvalues, eigenvectors = np.linalg.eigh(normal)
    singular = np.sqrt(np.clip(eigenvalues, 0.0, None))
    rank = (singular > rank_tolerance).sum(axis=1)
    homogeneous = eigenvectors[:, :, 0]
    w = homogeneous[:, 3]
    at_infinity = np.abs(w) < 1e-12
    points = homogeneous[:, :3] / np.where(at_infinity, 1.0, w)[:, None]

    owner = obs.owner
    point_of = points[owner]
    predicted, depth = project(K, obs.R_WC, obs.p_WC, point_of)
    pixel_error = np.hypot(*(predicted - obs.uv).T)
    distance = np.linalg.norm(obs.p_WC - point_of, axis=1)
    first = starts[:-1][nonempty]
    far = np.zeros(n, bool)
    behind = np.zeros(n, bool)
    worst = np.zeros(n)
    far[nonempty] = np.maximum.reduceat(distance, first) > max_distance_m
    behind[nonempty] = np.minimum.reduceat(depth, first) <= MIN_DEPTH_M
    worst[nonempty] = np.maximum.reduceat(np.where(depth > MIN_DEPTH_M, pixel_error, np.inf),
                                          first)
    status = np.full(n, VALID)
    status[worst > max_error_px] = OUTLIER
    status[far | at_infinity] = FAR_POINT
    status[behind] = BEHIND_CAMERA  # GTSAM's cheirality exception comes first
    status[(rank < 3) | (lengths < 2)] = DEGENERATE
    valid = status == VALID
    points[~valid] = np.nan

    min_range = np.zeros(n)
    min_range[nonempty] = np.minimum.reduceat(distance, first)
    whitened = np.where(depth > MIN_DEPTH_M, pixel_error / sigma, np.inf)
    angles = (_max_ray_angles_deg(obs.p_WC, point_of, starts) if parallax
              else np.full(n, np.nan))
    return Triangulated(status, points, angles, min_range, whitened, starts)


def leave_one_out(obs: Observations, K: np.ndarray, sigma: float, rank_tolerance: float,
                  max_distance_m: float, max_error_px: float, gate: float) -> np.ndarray:
    """Per track, the one observation whose removal leaves a valid triangulation with every
    other observation within ``gate`` (whitened), the removal leaving the smallest worst
    error; -1 where no single removal does, and for tracks of fewer than three.

    A gross outlier does not just stand out at the point the track triangulates to: it
    drags the point, and past ``max_error_px`` (or behind a camera) the whole track is
    invalid, its smart factor inactive, and the worst error at the dragged point names no
    culprit. Triangulating the track without each of its observations in turn does."""
    n = obs.num_tracks
    lengths = np.diff(obs.starts)
    culprit = np.full(n, -1)
    tried = np.flatnonzero(lengths >= 3)
    if len(tried) == 0:
        return culprit
    # one sub-track per (track, dropped observation j): the track's rows but row j
    size = lengths[tried]
    dropped = np.arange(size.sum()) - np.repeat(np.cumsum(size) - size, size)
    sub_lengths = np.repeat(size - 1, size)
    begin = np.repeat(obs.starts[:-1][tried], size)
    within = np.arange(sub_lengths.sum()) - np.repeat(np.cumsum(sub_lengths) - sub_lengths,
                                                      sub_lengths)
    skip = np.repeat(dropped, sub_lengths)
    index = np.repeat(begin, sub_lengths) + within + (within >= skip)
    starts = np.concatenate([[0], np.cumsum(sub_lengths)]).astype(int)
    found = triangulate(Observations(obs.R_WC[index], obs.p_WC[index], obs.uv[index], starts),
                        K, sigma, rank_tolerance, max_distance_m, max_error_px, parallax=False)
    worst = np.full(len(sub_lengths), np.inf)
    ok = found.status == VALID
    worst[ok] = np.maximum.reduceat(found.whitened, starts[:-1])[ok]
    first = np.concatenate([[0], np.cumsum(lengths[tried])[:-1]]).astype(int)
    best = np.minimum.reduceat(worst, first)
    for k, t in enumerate(tried):
        if best[k] <= gate:
            candidates = worst[first[k]:first[k] + lengths[t]]
            culprit[t] = int(np.argmin(candidates))
    return culprit


def _max_ray_angles_deg(centers: np.ndarray, points: np.ndarray,
                        starts: np.ndarray) -> np.ndarray:
    """Per track, the largest angle at the point between the rays to two of its camera
    centres (see ``smart_factors.triangulation_angle_deg``), from padded ray arrays."""
    n = len(starts) - 1
    lengths = np.diff(starts)
    if n == 0 or lengths.max(initial=0) == 0:
        return np.zeros(n)
    rays = centers - points
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    width = int(lengths.max())
    padded = np.zeros((n, width, 3))
    owner = np.repeat(np.arange(n), lengths)
    slot = np.arange(len(rays)) - np.repeat(starts[:-1], lengths)
    padded[owner, slot] = rays
    cosines = np.einsum("tai,tbi->tab", padded, padded)
    present = np.zeros((n, width), bool)
    present[owner, slot] = True
    pair = present[:, :, None] & present[:, None, :]
    cosines = np.where(pair, cosines, 1.0)
    angles = np.degrees(np.arccos(np.clip(cosines.min(axis=(1, 2)), -1.0, 1.0)))
    return np.where(np.isfinite(angles), angles, 0.0)
