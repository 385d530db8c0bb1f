"""Trajectory accuracy, latency and consistency metrics.

Accuracy is computed with evo (association, Umeyama alignment, APE/RPE), so the numbers
are directly comparable with what other VIO papers and tools report. Only the 4-DoF
"posyaw" alignment (yaw about gravity plus translation, the OpenVINS / rpg convention for
VIO, whose roll and pitch are observable) is implemented here, because evo 1.38 has no
yaw-only alignment.

Trajectories are duck-typed: anything with ``t_ns`` (int64, N), ``positions`` (N, 3) and
``quats_xyzw`` (N, 4) attributes works, in particular ``vio_backend.io.groundtruth``'s
``Trajectory``.

Consistency helpers follow the convention of the published pose covariance (DESIGN §2):
δp = p_est − p_true in world coordinates, δθ with R_est = Exp(δθ)·R_true, ordered
[δp; δθ] like ROS's [x, y, z, roll, pitch, yaw].
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Sequence

import numpy as np
from evo import EvoException
from evo.core import lie_algebra, sync
from evo.core.metrics import APE, RPE, PoseRelation, StatisticsType, Unit
from evo.core.trajectory import PoseTrajectory3D

from vio_backend.core.geometry import so3_log

Alignment = Literal["se3", "posyaw", "none"]

#: Fewer matched poses than this leave the alignment under-determined or meaningless.
MIN_MATCHED_POSES = 3


@dataclass(frozen=True)
class AteResult:
    """Absolute trajectory error of an estimate against a reference.

    ``rotation``/``translation`` form the transform T applied to the estimate
    (p_aligned = rotation @ p_est + translation). The arrays hold only the matched pairs,
    in estimate time order; ``t_ns`` are the estimate's stamps of those pairs.
    """

    rmse_m: float
    mean_m: float
    median_m: float
    max_m: float
    num_matched: int
    coverage: float
    alignment: str
    t_ns: np.ndarray
    positions: np.ndarray
    quats_xyzw: np.ndarray
    ref_positions: np.ndarray
    ref_quats_xyzw: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray

    def summary(self) -> dict[str, Any]:
        """The scalar part as plain Python values, ready for JSON."""
        return {
            "rmse_m": float(self.rmse_m),
            "mean_m": float(self.mean_m),
            "median_m": float(self.median_m),
            "max_m": float(self.max_m),
            "num_matched": int(self.num_matched),
            "coverage": float(self.coverage),
            "alignment": self.alignment,
        }


def _columns(traj: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated (t_ns, positions, quats_xyzw) arrays of a duck-typed trajectory."""
    t_ns = np.asarray(traj.t_ns, dtype=np.int64).reshape(-1)
    positions = np.asarray(traj.positions, dtype=float).reshape(-1, 3)
    quats = np.asarray(traj.quats_xyzw, dtype=float).reshape(-1, 4)
    if not (len(t_ns) == len(positions) == len(quats)):
        raise ValueError(
            f"trajectory arrays disagree in length: t_ns {len(t_ns)}, "
            f"positions {len(positions)}, quats_xyzw {len(quats)}")
    if np.any(np.diff(t_ns) < 0):
        raise ValueError("trajectory stamps must be in time order")
    return t_ns, positions, quats


def _to_evo(t_ns: np.ndarray, positions: np.ndarray, quats_xyzw: np.ndarray,
            t0_ns: int) -> PoseTrajectory3D:
    """evo trajectory with stamps in seconds since ``t0_ns``.

    Subtracting a common origin in integer nanoseconds first keeps the float seconds
    exact to the nanosecond; epoch stamps (~1.4e9 s) would lose about 0.2 µs.
    """
    return PoseTrajectory3D(positions_xyz=positions,
                            orientations_quat_wxyz=quats_xyzw[:, [3, 0, 1, 2]],
                            timestamps=(t_ns - t0_ns) / 1e9)


@dataclass(frozen=True)
class _Matched:
    """Time-associated copies of estimate and reference, plus which estimate poses matched."""

    est: PoseTrajectory3D
    ref: PoseTrajectory3D
    est_t_ns: np.ndarray
    coverage: float


def _associate(estimate: Any, reference: Any, max_diff_s: float) -> _Matched:
    """Pair estimate and reference poses by nearest stamp (evo, |Δt| <= max_diff_s)."""
    est_t, est_p, est_q = _columns(estimate)
    ref_t, ref_p, ref_q = _columns(reference)
    if len(est_t) == 0 or len(ref_t) == 0:
        raise ValueError(
            f"cannot evaluate: estimate has {len(est_t)} poses, reference {len(ref_t)}")
    t0 = int(min(est_t[0], ref_t[0]))
    est_full = _to_evo(est_t, est_p, est_q, t0)
    ref_full = _to_evo(ref_t, ref_p, ref_q, t0)
    try:
        est, ref = sync.associate_trajectories(est_full, ref_full, max_diff=max_diff_s)
    except sync.SyncException:
        num = 0
    else:
        num = est.num_poses
    if num < MIN_MATCHED_POSES:
        raise ValueError(
            f"only {num} estimate poses have a reference pose within {max_diff_s * 1e3:g} ms "
            f"(need >= {MIN_MATCHED_POSES}); estimate spans "
            f"{(est_t[0] - t0) / 1e9:.3f}..{(est_t[-1] - t0) / 1e9:.3f} s, reference "
            f"{(ref_t[0] - t0) / 1e9:.3f}..{(ref_t[-1] - t0) / 1e9:.3f} s")
    # evo returns copies; their stamps are bit-identical to est_full's, so they index back.
    idx = np.searchsorted(est_full.timestamps, est.timestamps)
    span = float(est_full.timestamps[-1] - est_full.timestamps[0])
    matched_span = float(est.timestamps.max() - est.timestamps.min())
    coverage = matched_span / span if span > 0 else 1.0
    return _Matched(est=est, ref=ref, est_t_ns=est_t[idx], coverage=coverage)


def posyaw_alignment(est_positions: np.ndarray,
                     ref_positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form yaw + translation (R, t) minimizing Σ‖R·p_est + t − p_ref‖².

    With centred points a (estimate) and b (reference), the cost depends on the yaw θ only
    through cos θ·Σ(a_x b_x + a_y b_y) + sin θ·Σ(a_x b_y − a_y b_x), so
    θ = atan2(Σ(a_x b_y − a_y b_x), Σ(a_x b_x + a_y b_y)) and t = mean(b) − R·mean(a).
    """
    a_mean = est_positions.mean(axis=0)
    b_mean = ref_positions.mean(axis=0)
    a = est_positions - a_mean
    b = ref_positions - b_mean
    cos_term = float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    sin_term = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    scale = float(np.sum(a[:, :2] ** 2) + np.sum(b[:, :2] ** 2))
    if np.hypot(cos_term, sin_term) <= 1e-12 * max(scale, 1e-300):
        raise ValueError("yaw alignment is degenerate: the trajectory has no horizontal extent")
    yaw = np.arctan2(sin_term, cos_term)
    c, s = np.cos(yaw), np.sin(yaw)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rotation, b_mean - rotation @ a_mean


def ate(estimate: Any, reference: Any, max_diff_s: float = 0.01,
        align: Alignment = "se3") -> AteResult:
    """Translational absolute trajectory error after aligning the estimate to the reference.

    ``align``: "se3" (evo's Umeyama without scale, the usual VIO choice), "posyaw" (4-DoF,
    for comparison with OpenVINS / rpg numbers) or "none" (frames assumed identical).
    ``coverage`` is the time span of the matched estimate poses over the estimate's whole
    span; gaps inside the span show up in ``num_matched`` only.
    Raises ValueError when fewer than 3 poses match or the alignment is degenerate.
    """
    matched = _associate(estimate, reference, max_diff_s)
    est, ref = matched.est, matched.ref
    if align == "se3":
        try:
            rotation, translation, _ = est.align(ref, correct_scale=False)
        except EvoException as exc:
            raise ValueError(f"SE(3) alignment failed: {exc}") from exc
    elif align == "posyaw":
        rotation, translation = posyaw_alignment(est.positions_xyz, ref.positions_xyz)
        est.transform(lie_algebra.se3(rotation, translation))
    elif align == "none":
        rotation, translation = np.eye(3), np.zeros(3)
    else:
        raise ValueError(f"unknown alignment {align!r}; use 'se3', 'posyaw' or 'none'")

    ape = APE(PoseRelation.translation_part)
    ape.process_data((ref, est))
    return AteResult(
        rmse_m=float(ape.get_statistic(StatisticsType.rmse)),
        mean_m=float(ape.get_statistic(StatisticsType.mean)),
        median_m=float(ape.get_statistic(StatisticsType.median)),
        max_m=float(ape.get_statistic(StatisticsType.max)),
        num_matched=int(est.num_poses),
        coverage=float(matched.coverage),
        alignment=align,
        t_ns=matched.est_t_ns,
        positions=np.array(est.positions_xyz),
        quats_xyzw=np.array(est.orientations_quat_wxyz)[:, [1, 2, 3, 0]],
        ref_positions=np.array(ref.positions_xyz),
        ref_quats_xyzw=np.array(ref.orientations_quat_wxyz)[:, [1, 2, 3, 0]],
        rotation=np.asarray(rotation, dtype=float),
        translation=np.asarray(translation, dtype=float),
    )


def scale_error(estimate: Any, reference: Any, max_diff_s: float = 0.01) -> float:
    """How much longer the estimate's distances are than the reference's, as a fraction
    (0.03: 3 % too long), from the Sim(3) Umeyama alignment (evo, ``correct_scale``): the
    metric scale error that a monocular estimator drifts in and stereo observes."""
    matched = _associate(estimate, reference, max_diff_s)
    try:
        _, _, s = matched.est.align(matched.ref, correct_scale=True)
    except EvoException as exc:
        raise ValueError(f"Sim(3) alignment failed: {exc}") from exc
    return float(1.0 / s - 1.0)


def _pairs_by_time(stamps_s: np.ndarray, delta_s: float) -> list[tuple[int, int]]:
    """Consecutive, non-overlapping index pairs at least ``delta_s`` apart in time.

    Mirrors evo's consecutive-pair selection by path length, with time in place of path
    (evo has no time unit for RPE).
    """
    pairs = []
    i = 0
    while True:
        j = int(np.searchsorted(stamps_s, stamps_s[i] + delta_s, side="left"))
        if j >= len(stamps_s):
            return pairs
        pairs.append((i, j))
        i = j


def rpe(estimate: Any, reference: Any, delta: float = 1.0,
        unit: Literal["m", "s"] = "m", max_diff_s: float = 0.01) -> dict[str, Any]:
    """Relative pose error over segments of ``delta`` metres of path or seconds.

    Segments are consecutive and taken on the reference (its path length is the true
    distance travelled, unaffected by estimator jitter). RPE is invariant to a global
    transform, so no alignment is needed. Returns
    {"delta", "delta_unit", "num_pairs", "trans_rmse_m", "rot_rmse_deg"}.
    Raises ValueError when too few poses match or no segment is long enough.
    """
    if delta <= 0:
        raise ValueError(f"RPE delta must be positive, got {delta}")
    if unit not in ("m", "s"):
        raise ValueError(f"unknown RPE unit {unit!r}; use 'm' or 's'")
    matched = _associate(estimate, reference, max_diff_s)
    est, ref = matched.est, matched.ref
    if unit == "m":
        metric = RPE(PoseRelation.full_transformation, delta=delta, delta_unit=Unit.meters,
                     all_pairs=False, pairs_from_reference=True)
        try:
            metric.process_data((ref, est))
        except EvoException as exc:
            raise ValueError(
                f"RPE over {delta:g} m: {exc} (reference path {ref.path_length:.2f} m)"
            ) from exc
        rel = metric.E
    else:
        pairs = _pairs_by_time(ref.timestamps, delta)
        if not pairs:
            raise ValueError(f"RPE over {delta:g} s: the matched poses span less than that")
        ref_poses, est_poses = ref.poses_se3, est.poses_se3
        rel = [RPE.rpe_base(ref_poses[i], ref_poses[j], est_poses[i], est_poses[j])
               for i, j in pairs]
    trans = np.array([np.linalg.norm(e[:3, 3]) for e in rel])
    rot = np.array([abs(lie_algebra.so3_log_angle(e[:3, :3], True)) for e in rel])
    return {
        "delta": float(delta),
        "delta_unit": unit,
        "num_pairs": int(len(trans)),
        "trans_rmse_m": float(np.sqrt(np.mean(np.square(trans)))),
        "rot_rmse_deg": float(np.sqrt(np.mean(np.square(rot)))),
    }


def latency_stats(samples_ms: Sequence[float] | np.ndarray) -> dict[str, float | None]:
    """p50/p95/p99/max/mean of timing samples [ms]; all None when there are none.

    None rather than 0 so that "nothing measured" cannot be mistaken for "instant".
    """
    x = np.asarray(samples_ms, dtype=float).reshape(-1)
    if x.size == 0:
        return {"p50": None, "p95": None, "p99": None, "max": None, "mean": None}
    p50, p95, p99 = np.percentile(x, [50.0, 95.0, 99.0])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99),
            "max": float(x.max()), "mean": float(x.mean())}


def pose_errors(est_R: np.ndarray, est_p: np.ndarray, true_R: np.ndarray,
                true_p: np.ndarray) -> np.ndarray:
    """(N, 6) errors [δp; δθ] in the convention of the published covariance.

    δp = p_est − p_true (world coordinates); δθ = Log(R_est·R_trueᵀ), i.e.
    R_est = Exp(δθ)·R_true, a rotation vector about the fixed world axes.
    """
    est_R = np.asarray(est_R, dtype=float).reshape(-1, 3, 3)
    true_R = np.asarray(true_R, dtype=float).reshape(-1, 3, 3)
    est_p = np.asarray(est_p, dtype=float).reshape(-1, 3)
    true_p = np.asarray(true_p, dtype=float).reshape(-1, 3)
    if not (len(est_R) == len(true_R) == len(est_p) == len(true_p)):
        raise ValueError("pose_errors: inputs disagree in length")
    d_theta = np.array([so3_log(Re @ Rt.T) for Re, Rt in zip(est_R, true_R)]).reshape(-1, 3)
    return np.hstack([est_p - true_p, d_theta])


def nees(errors: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """Normalized estimation error squared eᵀP⁻¹e per sample, shape (N,).

    For a consistent estimator each value is χ²(k)-distributed, with mean k.
    """
    e = np.asarray(errors, dtype=float)
    P = np.asarray(covs, dtype=float)
    if e.ndim != 2 or P.shape != (e.shape[0], e.shape[1], e.shape[1]):
        raise ValueError(f"nees: need errors (N, k) and covs (N, k, k), got {e.shape}, {P.shape}")
    # b as explicit column vectors: numpy 2 no longer treats an (N, k) b as a stack.
    solved = np.linalg.solve(P, e[..., None])[..., 0]
    return np.einsum("ni,ni->n", e, solved)


def chi2_band(dof: int, num_runs: int, num_samples: int = 1,
              confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band that the mean NEES of a consistent estimator falls in.

    The mean of M = num_runs·num_samples independent χ²(dof) values is χ²(dof·M)/M.
    Samples along one run are correlated in time, so num_samples > 1 gives a band that is
    too narrow; it is meant for averaging over independent Monte-Carlo runs.
    """
    # scipy.stats costs ~0.5 s to import; only consistency evaluation needs it.
    from scipy.stats import chi2

    m = int(num_runs) * int(num_samples)
    if dof <= 0 or m <= 0:
        raise ValueError(f"chi2_band: need dof > 0 and samples > 0, got {dof}, {m}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"chi2_band: confidence must be in (0, 1), got {confidence}")
    tail = (1.0 - confidence) / 2.0
    lo, hi = chi2.ppf([tail, 1.0 - tail], dof * m) / m
    return float(lo), float(hi)
