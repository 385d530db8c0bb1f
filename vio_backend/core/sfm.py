"""Vision-only structure from motion over a short window of frames, up to scale.

The first half of a moving start (VINS-Mono, Qin, Li, Shen, T-RO 2018, §V-A): the IMU
cannot give a velocity, so the window's camera motion comes from the images alone and the
metric scale is found later, against the IMU (``vi_alignment.py``).

1. The reference pair is the oldest frame whose tracks, shared with the newest frame,
   show enough parallax; the five-point algorithm in RANSAC (``cv2.findEssentialMat``)
   and ``cv2.recoverPose`` give their relative pose, the baseline of length 1 sets the
   scale. Parallax is measured after removing the pair's rotation, so a pure rotation,
   whose essential matrix is meaningless, is refused.
2. The pair's inlier tracks are triangulated; every other frame is located by PnP in
   RANSAC against those points; the remaining tracks are triangulated from their two
   farthest-apart observations.
3. A bundle adjustment (GTSAM, projection factors with a Huber loss, Levenberg-Marquardt)
   refines poses and points with the reference camera fixed and its distance to the
   newest camera fixed at 1 (the gauge: frame and scale). Observations still far off afterwards
   are outliers and are left out of the result.

Everything is in the reference camera's frame ``l``, in pixels of the ideal pinhole.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import gtsam
import numpy as np
from gtsam.symbol_shorthand import C, L

from .types import FeatureFrame

# Reference pair: at least this many shared tracks, and this rotation-compensated median
# parallax [px] (VINS-Mono asks 30 px of average parallax with >= 20 correspondences of
# its 150 features; the median of the rotation-compensated flow is the stricter measure).
# A front-end with 20 tracks per image rarely keeps 20 of them from the reference frame to
# the newest, so frames sharing fewer (down to SPARSE_PAIR_TRACKS) are tried when no
# frame sharing MIN_PAIR_TRACKS gives a pair: the pair only seeds the window, whose
# scale, gravity and refinement are judged on every track and the IMU afterwards.
MIN_PAIR_TRACKS = 20
SPARSE_PAIR_TRACKS = 12
MIN_PARALLAX_PX = 15.0
# RANSAC thresholds [px] at 1 px feature noise: the essential matrix, a point's
# reprojection into the two frames it is triangulated from, and PnP. A point triangulated
# from a pair of little parallax carries a depth error that reprojects several pixels off
# in a frame far from the pair (2.7-10 px on 30-track room flights, where every frame's
# PnP then found fewer than 10 inliers at 3 px); the bundle adjustment, robust, fixes
# those, so the PnP gate only has to catch gross errors.
RANSAC_PX = 1.5
TRIANGULATION_PX = 3.0
PNP_RANSAC_PX = 8.0
# Work per attempt, bounded whatever the input: RANSAC iterations of one essential-matrix
# fit (200 find a 5-point sample of inliers at 99.9 % when half the tracks are inliers),
# and the frames tried as the reference. Without a bound, tracks that fit no motion made
# OpenCV run to its 1000 iterations on every frame of the window: 4 s per attempt.
RANSAC_ITERATIONS = 200
MAX_PAIRS_TRIED = 5
# Inliers needed: of the reference pair, and of each PnP (EPnP needs 4 points at least;
# 6 leave RANSAC a check). A pair of GOOD_PAIR_INLIERS is taken at once, the oldest first.
MIN_PAIR_INLIERS = 10
GOOD_PAIR_INLIERS = 30
MIN_PNP_INLIERS = 6
# A point seen at less than this angle by its two farthest cameras is not triangulated.
MIN_TRIANGULATION_DEG = 0.5
# After the bundle adjustment an observation farther off than this [px] is an outlier.
OUTLIER_PX = 3.0
HUBER_PX = 1.5
BA_ITERATIONS = 6  # the visual-inertial refinement polishes what is left


@dataclass(frozen=True)
class SfmResult:
    """Camera poses of the window in the reference camera frame ``l`` (``R_lc[k]``,
    ``p_lc[k]``: camera k's orientation and centre), the newest camera at distance 1 from
    the reference one; triangulated points; the inlier observations (track id -> {frame
    index: pixel}); or, when ``ok`` is false, why not."""

    ok: bool
    reason: str
    reference: int = -1
    parallax_px: float = 0.0
    pair_inliers: int = 0
    R_lc: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    p_lc: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    points: dict[int, np.ndarray] = field(default_factory=dict)
    observations: dict[int, dict[int, np.ndarray]] = field(default_factory=dict)
    reprojection_px: float = 0.0  # RMS of the inlier observations after the adjustment


def _refused(reason: str, **figures: float) -> SfmResult:
    return SfmResult(False, reason, **figures)


def pixel_tracks(frames: list[FeatureFrame], K: np.ndarray) -> dict[int, dict[int, np.ndarray]]:
    """Track id -> {frame index: ideal-pinhole pixel}, for the tracks of ``frames``."""
    tracks: dict[int, dict[int, np.ndarray]] = {}
    for k, frame in enumerate(frames):
        uv = np.asarray(frame.xy, dtype=float).reshape(-1, 2) @ K[:2, :2].T + K[:2, 2]
        for track_id, pixel in zip(np.asarray(frame.ids), uv):
            if np.all(np.isfinite(pixel)):
                tracks.setdefault(int(track_id), {})[k] = pixel
    return tracks


def solve(frames: list[FeatureFrame], K: np.ndarray, pixel_sigma: float = 1.0) -> SfmResult:
    """Structure from motion over ``frames`` (oldest first) with the intrinsics ``K``."""
    n = len(frames)
    tracks = pixel_tracks(frames, K)
    pair = _reference_pair(tracks, n, K)
    if not pair.ok:
        return pair
    l, R, t = pair.reference, pair.R_lc[0], pair.p_lc[0]  # camera n-1 from camera l
    poses: dict[int, np.ndarray] = {l: np.eye(4), n - 1: _pose(R, t)}  # world(l) -> camera
    points = _triangulate(tracks, poses, [i for i in tracks if l in tracks[i] and n - 1 in tracks[i]],
                          K)
    order = list(range(n - 2, l, -1)) + list(range(l - 1, -1, -1))
    for k in order:  # from the neighbours of solved frames outwards
        T = _locate(tracks, points, k, K)
        if T is None:
            return _refused(f"too few PnP inliers in frame {k} of {n}",
                            parallax_px=pair.parallax_px, pair_inliers=pair.pair_inliers)
        poses[k] = T
        points.update(_triangulate(tracks, poses, [i for i in tracks if i not in points], K))
    poses, points, observations, rms = _bundle_adjust(tracks, poses, points, K, l, n - 1,
                                                      pixel_sigma)
    R_lc = np.array([poses[k][:3, :3].T for k in range(n)])
    p_lc = np.array([-poses[k][:3, :3].T @ poses[k][:3, 3] for k in range(n)])
    return SfmResult(True, "ok", l, pair.parallax_px, pair.pair_inliers, R_lc, p_lc, points,
                     observations, rms)


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 world-to-camera transform [R | t]."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.ravel(t)
    return T


def _reference_pair(tracks: dict[int, dict[int, np.ndarray]], n: int,
                    K: np.ndarray) -> SfmResult:
    """The reference frame l and its relative pose to the newest frame (``R_lc[0]``,
    ``p_lc[0]`` hold R, t of x_new = R x_l + t): the oldest frame with enough parallax
    and ``GOOD_PAIR_INLIERS``, else the one of the most inliers with enough
    parallax (old frames share few tracks with the newest one, young ones little
    parallax). At most ``MAX_PAIRS_TRIED`` frames are tried, spread over those sharing
    ``MIN_PAIR_TRACKS`` with the newest, oldest first; if none of them gives a pair, as
    many of those sharing ``SPARSE_PAIR_TRACKS``."""
    newest = n - 1
    candidates: list[SfmResult] = []
    best_parallax, most_inliers, most_epipolar, most_flow = 0.0, 0, 0, 0.0
    shared = {l: [i for i, obs in tracks.items() if l in obs and newest in obs]
              for l in range(n - 1)}
    dense = [l for l in range(n - 1) if len(shared[l]) >= MIN_PAIR_TRACKS]
    sparse = [l for l in range(n - 1) if SPARSE_PAIR_TRACKS <= len(shared[l]) < MIN_PAIR_TRACKS]
    for tier in (dense, sparse):  # the sparse frames only when no dense one gives a pair
        if candidates:
            break
        for l in _spread(tier):
            ids = shared[l]
            a = np.array([tracks[i][l] for i in ids])
            b = np.array([tracks[i][newest] for i in ids])
            most_flow = max(most_flow, float(np.median(np.linalg.norm(a - b, axis=1))))
            E, mask = cv2.findEssentialMat(a, b, K, method=cv2.RANSAC, prob=0.999,
                                           threshold=RANSAC_PX, maxIters=RANSAC_ITERATIONS)
            if E is None or E.shape != (3, 3):
                continue
            most_epipolar = max(most_epipolar, int(np.count_nonzero(mask)))
            _, R, t, mask = cv2.recoverPose(E, a, b, K, mask=mask)
            inliers = mask.ravel() > 0
            count = int(inliers.sum())
            most_inliers = max(most_inliers, count)
            if count < MIN_PAIR_INLIERS:
                continue
            parallax = _compensated_parallax(a[inliers], b[inliers], R, K)
            best_parallax = max(best_parallax, parallax)
            if parallax < MIN_PARALLAX_PX:
                continue
            pair = SfmResult(True, "ok", l, parallax, count, R[None], t.ravel()[None])
            if count >= GOOD_PAIR_INLIERS:
                return pair
            candidates.append(pair)
    if candidates:
        return max(candidates, key=lambda pair: pair.pair_inliers)
    if most_inliers == 0:
        return _refused(f"fewer than {SPARSE_PAIR_TRACKS} tracks shared with the newest frame")
    if most_flow < MIN_PARALLAX_PX:
        return _refused(f"too little parallax (features moved {most_flow:.1f} px)",
                        parallax_px=most_flow, pair_inliers=most_inliers)
    if most_inliers < MIN_PAIR_INLIERS and most_epipolar >= MIN_PAIR_INLIERS:
        # the epipolar constraint holds, yet few points triangulate in front of both
        # cameras: the essential matrix of a rotation without translation
        return _refused(f"too little parallax (a rotation: {most_inliers} of {most_epipolar} "
                        f"points in front of both cameras)", pair_inliers=most_inliers)
    if most_inliers < MIN_PAIR_INLIERS:
        return _refused(f"too few inliers for the relative pose ({most_inliers})",
                        pair_inliers=most_inliers)
    return _refused(f"too little parallax ({best_parallax:.1f} px < {MIN_PARALLAX_PX:g})",
                    parallax_px=best_parallax, pair_inliers=most_inliers)


def _spread(frames: list[int]) -> list[int]:
    """At most ``MAX_PAIRS_TRIED`` of ``frames``, spread over them, in their order."""
    if len(frames) <= MAX_PAIRS_TRIED:
        return frames
    picks = np.linspace(0, len(frames) - 1, MAX_PAIRS_TRIED).round().astype(int)
    return [frames[i] for i in sorted(set(picks))]


def _compensated_parallax(a: np.ndarray, b: np.ndarray, R: np.ndarray, K: np.ndarray) -> float:
    """Median distance [px] between the pixels ``b`` and the pixels ``a`` rotated by R into
    b's camera: what is left after the rotation is the parallax of the translation."""
    rays = np.c_[a, np.ones(len(a))] @ np.linalg.inv(K).T @ R.T
    rotated = rays[:, :2] / rays[:, 2:3] @ K[:2, :2].T + K[:2, 2]
    return float(np.median(np.linalg.norm(rotated - b, axis=1)))


def _triangulate(tracks: dict[int, dict[int, np.ndarray]], poses: dict[int, np.ndarray],
                 ids: list[int], K: np.ndarray) -> dict[int, np.ndarray]:
    """Points of ``ids`` from their two farthest-apart solved observations (DLT), kept
    when in front of both cameras, reprojected within the PnP threshold and seen at a
    useful angle."""
    out: dict[int, np.ndarray] = {}
    for i in ids:
        seen = sorted(k for k in tracks[i] if k in poses)
        if len(seen) < 2:
            continue
        a, b = seen[0], seen[-1]
        Pa, Pb = K @ poses[a][:3], K @ poses[b][:3]
        X = cv2.triangulatePoints(Pa, Pb, tracks[i][a].reshape(2, 1), tracks[i][b].reshape(2, 1))
        if abs(X[3, 0]) < 1e-12:
            continue
        X = X[:3, 0] / X[3, 0]
        ok = True
        centers = []
        for k in (a, b):
            p_c = poses[k][:3, :3] @ X + poses[k][:3, 3]
            uv = (K @ p_c)[:2] / p_c[2] if p_c[2] > 1e-6 else None
            if uv is None or np.linalg.norm(uv - tracks[i][k]) > TRIANGULATION_PX:
                ok = False
                break
            centers.append(-poses[k][:3, :3].T @ poses[k][:3, 3])
        if not ok:
            continue
        ra, rb = centers[0] - X, centers[1] - X
        cos = ra @ rb / (np.linalg.norm(ra) * np.linalg.norm(rb))
        if np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) >= MIN_TRIANGULATION_DEG:
            out[i] = X
    return out


def _locate(tracks: dict[int, dict[int, np.ndarray]], points: dict[int, np.ndarray], k: int,
            K: np.ndarray) -> np.ndarray | None:
    """Frame k's world-to-camera pose by PnP in RANSAC, or None with too few inliers."""
    ids = [i for i in points if k in tracks[i]]
    if len(ids) < MIN_PNP_INLIERS:
        return None
    object_points = np.array([points[i] for i in ids])
    image_points = np.array([tracks[i][k] for i in ids])
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        object_points, image_points, K, None, iterationsCount=100,
        reprojectionError=PNP_RANSAC_PX, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inliers is None or len(inliers) < MIN_PNP_INLIERS:
        return None
    inliers = inliers.ravel()
    _, rvec, tvec = cv2.solvePnP(object_points[inliers], image_points[inliers], K, None,
                                 rvec, tvec, useExtrinsicGuess=True,
                                 flags=cv2.SOLVEPNP_ITERATIVE)
    return _pose(cv2.Rodrigues(rvec)[0], tvec)


def _bundle_adjust(tracks: dict[int, dict[int, np.ndarray]], poses: dict[int, np.ndarray],
                   points: dict[int, np.ndarray], K: np.ndarray, fixed: int, scale_frame: int,
                   pixel_sigma: float
                   ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray],
                              dict[int, dict[int, np.ndarray]], float]:
    """Refine camera poses and points; returns them, the inlier observations and their
    RMS reprojection error [px]."""
    calibration = gtsam.Cal3_S2(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2])
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(HUBER_PX / pixel_sigma),
        gtsam.noiseModel.Isotropic.Sigma(2, pixel_sigma))
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, T in poses.items():
        values.insert(C(k), gtsam.Pose3(np.linalg.inv(T)))  # camera pose in world(l)
    for i, X in points.items():
        values.insert(L(i), gtsam.Point3(*X))
        for k, uv in tracks[i].items():
            if k in poses:
                graph.add(gtsam.GenericProjectionFactorCal3_S2(uv, noise, C(k), L(i),
                                                               calibration))
    graph.add(gtsam.PriorFactorPose3(C(fixed), values.atPose3(C(fixed)),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    # the baseline to the newest camera keeps length 1 (the scale); its direction is free
    graph.add(gtsam.RangeFactorPose3(C(fixed), C(scale_frame), 1.0,
                                     gtsam.noiseModel.Isotropic.Sigma(1, 1e-6)))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(BA_ITERATIONS)
    params.setRelativeErrorTol(1e-3)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    solved = {k: np.linalg.inv(result.atPose3(C(k)).matrix()) for k in poses}
    refined = {i: np.asarray(result.atPoint3(L(i))) for i in points}
    observations: dict[int, dict[int, np.ndarray]] = {}
    squared = []
    for i, X in refined.items():
        kept = {}
        for k, uv in tracks[i].items():
            if k not in solved:
                continue
            p_c = solved[k][:3, :3] @ X + solved[k][:3, 3]
            if p_c[2] <= 1e-6:
                continue
            error = float(np.linalg.norm((K @ p_c)[:2] / p_c[2] - uv))
            if error <= OUTLIER_PX * pixel_sigma:
                kept[k] = uv
                squared.append(error**2)
        if len(kept) >= 2:
            observations[i] = kept
    rms = float(np.sqrt(np.mean(squared))) if squared else float("inf")
    return solved, {i: refined[i] for i in observations}, observations, rms
