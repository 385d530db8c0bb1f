"""Initialization in motion: the window's states from its images and IMU, or why not.

A rig that is already moving has no rest to start from, so the states of a short window
of frames (2-3 s) are found as VINS-Mono does (Qin, Li, Shen, T-RO 2018, §V):
vision-only structure from motion up to scale (``sfm.py``), then visual-inertial
alignment for gyro bias, velocities, gravity and scale (``vi_alignment.py``). A solution
is refused, with the reason, when the window cannot carry it: too little parallax, too
few inliers, a negative or implausible scale, a gravity magnitude far from the known one,
a large alignment residual, or a miniature of the window (a second solution of slow
windows: its points within a few lever arms of the camera, or a refinement restarted from
a larger scale that does not come back).

The aligned guess then starts a batch Levenberg-Marquardt over the window with the factors
the backend uses (``CombinedImuFactor`` preintegrated as in ``preintegration.py``, smart
projection factors from ``SmartFactorBuilder``), a gauge prior (position and yaw of the
first state) and a weak bias prior. Its marginal covariance of the newest state is what
the backend's priors are built from, so the handover is as uncertain as the data says.

With a stereo rig the scale is not left to the IMU: the depth of the points both cameras
see in a window frame, over their depth in the SfM, gives metres per SfM unit
(``stereo_scale``), the alignment holds it, and the refinement's factors take the cam1
observations too, so the window's metric scale is what the baseline says.

The world is gravity-aligned (z up) and its yaw is the rest start's convention: the first
body's "up" is carried onto +z by the shortest arc (``gravity_aligned_rotation``); the
first body sits at the origin.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from . import sfm
from .config import Config
from .imu_buffer import ImuBuffer
from .preintegration import make_params, preintegrate
from .rest import gravity_aligned_rotation
from .smart_factors import SmartFactorBuilder
from .tracks import Track
from .triangulation import VALID
from .types import FeatureFrame
from .vi_alignment import Alignment, align

# Window: up to this many frames, at least this far apart (2.85 s of images at 20 Hz).
# Scale is seen through acceleration, which shows in Δp as ½·a·T²: on room-scale flights
# with the backend's IMU noise, 2 s windows left the scale 8-9 % uncertain (errors
# 2.5-13 %), 2.85 s windows 4.5-5 % (errors 1-8.5 %). A shorter window is tried while the
# longer one is not there yet; the marginal's scale sigma decides whether it is enough.
WINDOW_FRAMES = 20
MIN_SPACING_NS = 140_000_000
# The estimator tries a start in motion once its recent frames span this long (shorter
# windows are refused for their scale sigma anyway), over frames of up to WINDOW_SPAN_NS.
MIN_WINDOW_NS = 1_500_000_000
WINDOW_SPAN_NS = 3_000_000_000
# Refusals. The scale is metres per unit SfM baseline: a window of ~1 s at up to a few
# m/s moves between 1 cm and 10 m.
MIN_SCALE, MAX_SCALE = 0.01, 10.0
MAX_GRAVITY_NORM_ERROR = 0.05
MAX_ALIGNMENT_RESIDUAL = 0.05  # RMS of the refined linear system [m, m/s]
MAX_SCALE_STD = 0.5  # relative, from the linear fit: catches only a scale left free;
# the fit also carries the SfM errors (15-35 % on windows that refine to 2-6 %), so
# the refinement's marginal judges the rest
MAX_VELOCITY_SIGMA = 0.15  # [m/s], newest state's marginal after the refinement
# Relative scale sigma from the refinement's marginal (the window's end-to-end distance):
# above it the window is refused and slides on, so a start several sigma off the true
# scale cannot happen; 0.1 lets a 2 s room-flight window through.
MAX_SCALE_SIGMA = 0.10
# A window can have two scales. On slow flights a miniature scene, 10-25x smaller and seen
# from centimetre moves, fits the images as well as the real one, and the IMU tells the
# two apart only by accelerations near its noise. The linear alignment errs low (it
# leaves out the accelerometer bias, and the SfM's noise dilutes its fit), so it can start
# the refinement in the miniature's basin, and the marginal, linearized there, still says
# 6-10 %. So a window that passes every other test is refined a second time, from its
# solution with every displacement from the first state and every velocity this many
# times larger. From a window's real scale the second refinement comes back, within this
# fraction; from a miniature it does not (it stays where it was put, or goes elsewhere).
SECOND_START_SCALE = 3.0
MAX_SCALE_DISAGREEMENT = 0.1
# The miniature exists because of the camera's lever arm: the rotation swings the camera
# through centimetres, and points a few lever arms away show the parallax that the real
# translation gives far ones. A second refinement from 3x can fall back into it, so the
# window is refused too when the median distance of its points from the nearest camera is
# below ``init.min_range_lever_arms`` lever arms (|T_BC's translation|). Real scales put the
# grid's points at 3.5-6 m, 50-90 lever arms; the accepted miniatures had 0.01-0.21 m.
MAX_ROTATION_RESIDUAL_DEG = 1.0  # SfM vs gyro rotations after the bias
MAX_SPEED = 20.0  # [m/s], as recovery.max_speed
# Batch refinement: gauge prior (position [m] and yaw [rad] of the first state; roll and
# pitch are left to gravity), weak bias prior, iterations.
GAUGE_SIGMA = 1e-3
ROLL_PITCH_SIGMA = 0.5
GYRO_BIAS_SIGMA = 0.02  # [rad/s] around the aligned value
REFINE_ITERATIONS = 10
MIN_TRACK_OBSERVATIONS = 3
# Stereo scale: pairs whose rays meet at less than this angle carry no depth (0.2 deg is
# 30 m at EuRoC's 11 cm baseline), and at least this many pairs make a scale; a pair's
# depth ratio further than STEREO_RATIO_GATE from the median is a left-right mismatch.
MIN_STEREO_ANGLE_DEG = 0.2
MIN_STEREO_PAIRS = 10
STEREO_RATIO_GATE = 0.2


@dataclass(frozen=True)
class InitState:
    """One frame's state in the gravity-aligned world."""

    t_ns: int
    pose: gtsam.Pose3
    velocity: np.ndarray
    bias: gtsam.imuBias.ConstantBias


@dataclass(frozen=True)
class InitFigures:
    """What the attempt measured, reported whether it succeeded or not."""

    parallax_px: float = 0.0
    pair_inliers: int = 0
    tracks: int = 0
    sfm_reprojection_px: float = 0.0
    scale: float = 0.0
    scale_std: float = 0.0
    gravity_norm_error: float = 0.0
    alignment_residual: float = 0.0
    rotation_residual_deg: float = 0.0
    scale_sigma: float = 0.0  # relative, from the refinement's marginal
    second_start_ratio: float = 0.0  # the second refinement's distance / the first's
    median_range_m: float = 0.0  # the refined points' median distance to the nearest camera
    duration_ms: float = 0.0
    stereo_pairs: int = 0  # (point, frame) pairs whose stereo depth set the scale


@dataclass(frozen=True)
class DynamicInit:
    """The window's states (oldest first) and the newest one's marginal covariance:
    ``joint_cov`` 9x9 over [pose (body tangent [ω; ρ]); velocity (world)], ``bias_cov``
    6x6 [acc; gyro]; or, when ``ok`` is false, the reason."""

    ok: bool
    reason: str
    figures: InitFigures
    states: list[InitState] = field(default_factory=list)
    joint_cov: np.ndarray = field(default_factory=lambda: np.zeros((9, 9)))
    bias_cov: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))


def select_frames(frames: Sequence[FeatureFrame], count: int = WINDOW_FRAMES,
                  min_spacing_ns: int = MIN_SPACING_NS) -> list[FeatureFrame]:
    """The newest ``count`` frames at least ``min_spacing_ns`` apart, oldest first,
    counting back from the newest frame (which is always kept)."""
    chosen: list[FeatureFrame] = []
    for frame in reversed(frames):
        if not chosen or chosen[-1].t_ns - frame.t_ns >= min_spacing_ns:
            chosen.append(frame)
            if len(chosen) == count:
                break
    return chosen[::-1]


def initialize(frames: Sequence[FeatureFrame], imu: ImuBuffer, cfg: Config) -> DynamicInit:
    """Try a moving start over ``frames`` (oldest first, see ``select_frames``); the IMU
    buffer must cover them."""
    start = time.perf_counter()
    frames = list(frames)
    figures = InitFigures()

    def refuse(reason: str) -> DynamicInit:
        return DynamicInit(False, reason, _timed(figures, start))

    if len(frames) < 4:
        return refuse(f"only {len(frames)} frames in the window")
    K = cfg.K
    cam0 = [frame.camera(0) for frame in frames]
    structure = sfm.solve(cam0, K, cfg["camera.pixel_sigma"])
    figures = InitFigures(structure.parallax_px, structure.pair_inliers,
                          len(structure.observations), structure.reprojection_px)
    if not structure.ok:
        return refuse(structure.reason)
    windows = [imu.window(a.t_ns, b.t_ns) for a, b in zip(frames[:-1], frames[1:])]
    params = make_params(cfg)
    gravity = cfg["imu.gravity"]
    cam1: dict[int, dict[int, np.ndarray]] = {}
    stereo = None
    if cfg["cameras.count"] > 1:
        cam1_rows = [frame.camera(1) for frame in frames]
        cam1 = sfm.pixel_tracks(cam1_rows, K)
        stereo = stereo_scale(structure, cam0, cam1_rows, cfg.camera_T_BC(0),
                              cfg.camera_T_BC(1))
    alignment = align(structure.R_lc, structure.p_lc, windows, params, cfg.T_BC, gravity,
                      None if stereo is None else stereo[:2])
    figures = InitFigures(structure.parallax_px, structure.pair_inliers,
                          len(structure.observations), structure.reprojection_px,
                          alignment.scale, alignment.scale_std, alignment.gravity_norm_error,
                          alignment.residual, alignment.rotation_residual_deg,
                          stereo_pairs=0 if stereo is None else stereo[2])
    why = _judge(alignment)
    if why:
        return refuse(why)
    guess = _world_states(frames, structure, alignment, cfg.T_BC)
    try:
        graph, solution, kept = _refine(guess, structure, cam1, windows, params, cfg)
        states, joint, bias_cov = _marginals(graph, solution, guess)
    except RuntimeError as exc:  # GTSAM: indeterminate system, cheirality
        return refuse(f"refinement failed: {exc}")
    if not np.all(np.isfinite(joint)) or np.linalg.norm(states[-1].velocity) > MAX_SPEED:
        return refuse("refinement diverged")
    figures = replace(figures, scale_sigma=_scale_sigma(states, joint))
    if figures.scale_sigma > MAX_SCALE_SIGMA:
        return refuse(f"scale not observable ({100 * figures.scale_sigma:.0f} % uncertain "
                      f"after the refinement)")
    velocity_sigma = float(np.sqrt(np.linalg.eigvalsh(joint[6:, 6:]).max()))
    if velocity_sigma > MAX_VELOCITY_SIGMA:
        return refuse(f"velocity not observable enough (sigma {velocity_sigma:.2f} m/s)")
    figures = replace(figures, median_range_m=_median_range(kept, solution, cfg))
    lever_arms = cfg["init.min_range_lever_arms"]
    if figures.median_range_m < lever_arms * float(np.linalg.norm(cfg.T_BC[:3, 3])):
        return refuse(f"scale not confirmed (the points lie {figures.median_range_m:.2f} m "
                      f"from the camera, within {lever_arms:g} lever arms: a miniature of "
                      "the scene)")
    try:
        second = _optimize(graph, _scaled(solution, len(guess), SECOND_START_SCALE))
    except RuntimeError as exc:
        return refuse(f"second refinement failed: {exc}")
    figures = replace(figures, second_start_ratio=_distance(second, len(guess))
                      / max(_distance(solution, len(guess)), 1e-12))
    if abs(figures.second_start_ratio - 1.0) > MAX_SCALE_DISAGREEMENT:
        return refuse(f"scale not confirmed (refined again from {SECOND_START_SCALE:g}x its "
                      f"scale, the window ends at {figures.second_start_ratio:.2f}x)")
    return DynamicInit(True, "initialized in motion", _timed(figures, start), states, joint,
                       bias_cov)


def stereo_scale(structure: sfm.SfmResult, cam0: list[FeatureFrame],
                 cam1: list[FeatureFrame], T_BC0: np.ndarray,
                 T_BC1: np.ndarray) -> tuple[float, float, int] | None:
    """Metres per SfM unit from stereo depth, its relative deviation and the pairs it came
    from; None with fewer than ``MIN_STEREO_PAIRS``. For every SfM point that both
    cameras see in a window frame, the depth along cam0's ray where it meets cam1's
    (metric) over the point's depth in that frame of the SfM: the median of the ratios,
    those within ``STEREO_RATIO_GATE`` of it kept (a left-right mismatch lands anywhere)."""
    T_01 = np.linalg.inv(T_BC0) @ T_BC1  # cam1 in cam0's frame
    R_01, t_01 = T_01[:3, :3], T_01[:3, 3]
    ratios = []
    for k, (left, right) in enumerate(zip(cam0, cam1)):
        if not len(right):
            continue
        ids0 = np.asarray(left.ids)
        order = np.argsort(ids0)
        ids1 = np.asarray(right.ids)
        at = order[np.minimum(np.searchsorted(ids0, ids1, sorter=order), len(order) - 1)] \
            if len(ids0) else np.zeros(0, dtype=int)
        both = [(i, int(j)) for i, j in enumerate(at)
                if len(ids0) and ids0[j] == ids1[i] and int(ids1[i]) in structure.points]
        if not both:
            continue
        rows1, rows0 = np.array([b[0] for b in both]), np.array([b[1] for b in both])
        d0 = np.c_[np.asarray(left.xy)[rows0], np.ones(len(rows0))]
        d1 = np.c_[np.asarray(right.xy)[rows1], np.ones(len(rows1))] @ R_01.T
        # least squares l0 d0 - l1 d1 = t_01 for the two ray lengths
        a, b, c = np.sum(d0 * d0, 1), -np.sum(d0 * d1, 1), np.sum(d1 * d1, 1)
        r0, r1 = d0 @ t_01, -(d1 @ t_01)
        det = a * c - b * b
        depth0 = (c * r0 - b * r1) / np.where(det > 0, det, np.inf)
        depth1 = (a * r1 - b * r0) / np.where(det > 0, det, np.inf)
        cosine = np.sum(d0 * d1, 1) / np.sqrt(a * c)
        angle = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
        points = np.array([structure.points[int(ids1[i])] for i in rows1])
        sfm_depth = (points - structure.p_lc[k]) @ structure.R_lc[k][:, 2]
        ok = (angle >= MIN_STEREO_ANGLE_DEG) & (depth0 > 0) & (depth1 > 0) & (sfm_depth > 0)
        ratios.extend(depth0[ok] / sfm_depth[ok])
    if len(ratios) < MIN_STEREO_PAIRS:
        return None
    ratios = np.asarray(ratios)
    median = float(np.median(ratios))
    kept = ratios[np.abs(ratios / median - 1.0) <= STEREO_RATIO_GATE]
    if len(kept) < MIN_STEREO_PAIRS:
        return None
    scale = float(np.median(kept))
    spread = 1.4826 * float(np.median(np.abs(kept - scale))) / scale
    return scale, spread / np.sqrt(len(kept)), len(kept)


def _timed(figures: InitFigures, start: float) -> InitFigures:
    return replace(figures, duration_ms=(time.perf_counter() - start) * 1e3)


def _distance(values: gtsam.Values, count: int) -> float:
    """The body's displacement from the window's first state to its newest [m]."""
    return float(np.linalg.norm(np.asarray(values.atPose3(X(count - 1)).translation())
                                - np.asarray(values.atPose3(X(0)).translation())))


def _median_range(observations: Views, values: gtsam.Values, cfg: Config) -> float:
    """The median distance of the window's triangulated points from their nearest
    camera at ``values`` [m]; 0 when none triangulates."""
    builder = SmartFactorBuilder(cfg)
    tracks = [_track(track_id, seen) for track_id, seen in observations.items()]
    frames = sorted({k for seen in observations.values() for k, _ in seen})
    found = builder.reprojections(tracks, builder.cameras(values, frames), parallax=False)
    valid = np.asarray(found.status) == VALID
    return float(np.median(np.asarray(found.min_range_m)[valid])) if valid.any() else 0.0


def _scaled(values: gtsam.Values, count: int, factor: float) -> gtsam.Values:
    """The window's states with every displacement from the first state and every
    velocity ``factor`` times larger (rotations and biases kept)."""
    out = gtsam.Values()
    p0 = np.asarray(values.atPose3(X(0)).translation())
    for k in range(count):
        pose = values.atPose3(X(k))
        out.insert(X(k), gtsam.Pose3(pose.rotation(),
                                     p0 + factor * (np.asarray(pose.translation()) - p0)))
        out.insert(V(k), factor * np.asarray(values.atVector(V(k))))
        out.insert(B(k), values.atConstantBias(B(k)))
    return out


def _scale_sigma(states: list[InitState], joint: np.ndarray) -> float:
    """Relative sigma of the distance travelled over the window: the newest position's
    marginal along the displacement (the first position is the gauge, held fixed), over
    the distance. Scale is the one direction the IMU alone fixes, so this is its sigma."""
    shift = np.asarray(states[-1].pose.translation()) - np.asarray(states[0].pose.translation())
    distance = float(np.linalg.norm(shift))
    if distance <= 0.0:
        return np.inf
    R = states[-1].pose.rotation().matrix()
    world = R @ joint[3:6, 3:6] @ R.T  # the pose's tangent translation is in the body frame
    u = shift / distance
    return float(np.sqrt(max(u @ world @ u, 0.0)) / distance)


def _judge(alignment: Alignment) -> str:
    """Why an alignment cannot be used, or '' when it can."""
    if alignment.rotation_residual_deg > MAX_ROTATION_RESIDUAL_DEG:
        return (f"rotations disagree with the gyro ({alignment.rotation_residual_deg:.2f} deg "
                f"RMS)")
    if alignment.gravity_norm_error > MAX_GRAVITY_NORM_ERROR:
        return f"gravity magnitude off by {100 * alignment.gravity_norm_error:.0f} %"
    if not MIN_SCALE <= alignment.scale <= MAX_SCALE:
        return f"implausible scale {alignment.scale:.3g}"
    if alignment.scale_std > MAX_SCALE_STD:
        return (f"scale not observable ({100 * alignment.scale_std:.0f} % uncertain: too "
                f"little acceleration)")
    if alignment.residual > MAX_ALIGNMENT_RESIDUAL:
        return f"large alignment residual {alignment.residual:.3f}"
    return ""


def _world_states(frames: list[FeatureFrame], structure: sfm.SfmResult,
                  alignment: Alignment, T_BC: np.ndarray) -> list[InitState]:
    """The aligned guess in the gravity-aligned world: the first body at the origin, its
    up direction on +z by the shortest arc (the rest start's yaw convention)."""
    R_lb = structure.R_lc @ T_BC[:3, :3].T
    p_lb = alignment.scale * structure.p_lc - R_lb @ T_BC[:3, 3]
    up_b0 = R_lb[0].T @ (-alignment.gravity_l / np.linalg.norm(alignment.gravity_l))
    R_wl = gravity_aligned_rotation(up_b0) @ R_lb[0].T
    bias = gtsam.imuBias.ConstantBias(np.zeros(3), alignment.gyro_bias)
    return [InitState(frame.t_ns, gtsam.Pose3(gtsam.Rot3(R_wl @ R), R_wl @ (p - p_lb[0])),
                      R_wl @ v, bias)
            for frame, R, p, v in zip(frames, R_lb, p_lb, alignment.velocities_l)]


def _refine(guess: list[InitState], structure: sfm.SfmResult,
            cam1: dict[int, dict[int, np.ndarray]], windows: list,
            params: gtsam.PreintegrationCombinedParams, cfg: Config
            ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, Views]:
    """Batch LM over the window from the aligned guess: its graph, solution and the
    observations it kept. The SfM's inlier tracks take their cam1 observations (``cam1``:
    track id -> {frame index: pixel}) too. Observations the solution reprojects beyond
    ``tracks.outlier_gate_sigma`` are dropped and the window solved once more: the SfM's
    RANSAC thresholds (several pixels) let wrong matches through that still pull the
    scale (10 % outliers moved it by 2.4 sigma before this)."""
    observations = {
        track_id: {**{(k, 0): uv for k, uv in seen.items()},
                   **{(k, 1): uv for k, uv in cam1.get(track_id, {}).items()}}
        for track_id, seen in structure.observations.items()}
    graph, values = window_graph(guess, observations, windows, params, cfg)
    result = _optimize(graph, values)
    kept = _gated(observations, result, SmartFactorBuilder(cfg), cfg["tracks.outlier_gate_sigma"])
    if sum(map(len, kept.values())) < sum(map(len, observations.values())):
        graph, _ = window_graph(guess, kept, windows, params, cfg)
        result = _optimize(graph, result)
    return graph, result, kept


def _marginals(graph: gtsam.NonlinearFactorGraph, result: gtsam.Values,
               guess: list[InitState]) -> tuple[list[InitState], np.ndarray, np.ndarray]:
    """The refined states and the newest state's marginals: [pose; velocity] and bias."""
    marginals = gtsam.Marginals(graph, result)
    last = len(guess) - 1
    joint = marginals.jointMarginalCovariance(gtsam.KeyVector([X(last), V(last)])).fullMatrix()
    bias_cov = marginals.marginalCovariance(B(last))
    states = [InitState(state.t_ns, result.atPose3(X(k)), np.asarray(result.atVector(V(k))),
                        result.atConstantBias(B(k))) for k, state in enumerate(guess)]
    return states, np.asarray(joint), np.asarray(bias_cov)


def _optimize(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.Values:
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(REFINE_ITERATIONS)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, lm).optimize()


Views = dict[int, dict[tuple[int, int], np.ndarray]]  # track -> (frame, camera) -> pixel


def _track(track_id: int, seen: dict[tuple[int, int], np.ndarray]) -> Track:
    views = sorted(seen)
    return Track(track_id, keyframes=[k for k, _ in views], uv=[seen[v] for v in views],
                 cams=[c for _, c in views])


def _gated(observations: Views, values: gtsam.Values, builder: SmartFactorBuilder,
           gate: float) -> Views:
    """Each track's observations within ``gate`` whitened pixels of the refined solution
    (a track that cannot be triangulated keeps none)."""
    kept: Views = {}
    for track_id, seen in observations.items():
        if len(seen) < MIN_TRACK_OBSERVATIONS:
            continue
        views = sorted(seen)
        check = builder.reprojection(_track(track_id, seen), values)
        if check.point_W is None:
            continue
        inside = {v: seen[v] for v, error in zip(views, check.whitened) if error <= gate}
        if len(inside) >= MIN_TRACK_OBSERVATIONS:
            kept[track_id] = inside
    return kept


def window_graph(guess: list[InitState], observations: Views, windows: list,
                 params: gtsam.PreintegrationCombinedParams, cfg: Config
                 ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The refinement's factors and the aligned guess as values: IMU factors between
    consecutive frames, a smart factor per SfM track seen often enough, the gauge prior
    and the weak bias prior."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, state in enumerate(guess):
        values.insert(X(k), state.pose)
        values.insert(V(k), state.velocity)
        values.insert(B(k), state.bias)
    for k, window in enumerate(windows):
        pim = preintegrate(params, guess[k].bias, *window)
        graph.add(gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim))
    builder = SmartFactorBuilder(cfg)
    for track_id, seen in observations.items():
        if len(seen) >= MIN_TRACK_OBSERVATIONS:
            graph.add(builder.build(_track(track_id, seen)))
    R0 = guess[0].pose.rotation().matrix()
    rotation_world = np.diag([ROLL_PITCH_SIGMA**2, ROLL_PITCH_SIGMA**2, GAUGE_SIGMA**2])
    pose_cov = np.zeros((6, 6))
    pose_cov[:3, :3] = R0.T @ rotation_world @ R0  # the prior is in body tangent space
    pose_cov[3:, 3:] = GAUGE_SIGMA**2 * np.eye(3)
    graph.add(gtsam.PriorFactorPose3(X(0), guess[0].pose,
                                     gtsam.noiseModel.Gaussian.Covariance(pose_cov)))
    graph.add(gtsam.PriorFactorConstantBias(B(0), guess[0].bias, gtsam.noiseModel.Diagonal.Sigmas(
        np.r_[np.full(3, cfg["init.acc_bias_sigma"]), np.full(3, GYRO_BIAS_SIGMA)])))
    return graph, values
