"""Accuracy and consistency metrics: hand-checked cases, invariances and one real trajectory."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from shared_data import shared_data

from vio_backend.core.geometry import quat_to_rot, rot_to_quat, so3_exp
from vio_backend.eval.metrics import (ate, chi2_band, latency_stats, nees, pose_errors,
                                      posyaw_alignment, rpe, scale_error)

from vio_backend.io.groundtruth import Trajectory

SHARED_DATA = shared_data()
T0_NS = 1_403_715_273_262_142_976  # EuRoC-like epoch stamps exercise the float conversion


def make_traj(t_ns: np.ndarray, positions: np.ndarray, rotations: np.ndarray) -> Trajectory:
    quats = np.array([rot_to_quat(R) for R in rotations])
    return Trajectory(t_ns=np.asarray(t_ns, dtype=np.int64), positions=np.asarray(positions),
                      quats_xyzw=quats, velocities=None)


def rot_z(yaw: float) -> np.ndarray:
    return so3_exp(np.array([0.0, 0.0, yaw]))


def lissajous(n: int = 400, dt_ns: int = 50_000_000) -> Trajectory:
    """A non-degenerate 3D trajectory (all three axes excited) with turning attitude."""
    t_ns = T0_NS + dt_ns * np.arange(n, dtype=np.int64)
    t = (t_ns - T0_NS) / 1e9
    p = np.column_stack([2.0 * np.sin(0.3 * t), 1.5 * np.cos(0.2 * t),
                         1.0 + 0.5 * np.sin(0.5 * t)])
    R = np.array([so3_exp(np.array([0.1 * np.sin(s), 0.05 * np.cos(s), 0.4 * s])) for s in t])
    return make_traj(t_ns, p, R)


def rotations_of(traj: Trajectory) -> np.ndarray:
    return np.array([quat_to_rot(q) for q in traj.quats_xyzw])


def transformed(traj: Trajectory, R: np.ndarray, t: np.ndarray) -> Trajectory:
    """The same motion expressed in another world frame: T·P for every pose P."""
    return make_traj(traj.t_ns, traj.positions @ R.T + t, R @ rotations_of(traj))


def test_ate_of_rigidly_moved_copy_is_zero() -> None:
    ref = lissajous()
    R = so3_exp(np.array([0.3, -0.2, 1.1]))
    t = np.array([4.0, -2.0, 0.7])
    est = transformed(ref, R, t)

    res = ate(est, ref, align="se3")

    assert res.rmse_m < 1e-9 and res.max_m < 1e-9
    assert res.num_matched == len(ref.t_ns) and res.coverage == pytest.approx(1.0)
    np.testing.assert_allclose(res.rotation, R.T, atol=1e-9)
    np.testing.assert_allclose(res.translation, -R.T @ t, atol=1e-9)
    # Orientations follow the alignment too.
    dots = np.abs(np.sum(res.quats_xyzw * res.ref_quats_xyzw, axis=1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-9)
    np.testing.assert_array_equal(res.t_ns, ref.t_ns)


def test_ate_constant_offset_without_alignment_is_the_offset() -> None:
    ref = lissajous()
    est = make_traj(ref.t_ns, ref.positions + np.array([0.1, 0.0, 0.0]), rotations_of(ref))

    res = ate(est, ref, align="none")

    for value in (res.rmse_m, res.mean_m, res.median_m, res.max_m):
        assert value == pytest.approx(0.1, abs=1e-12)
    # SE(3) alignment removes a pure offset entirely.
    assert ate(est, ref, align="se3").rmse_m < 1e-9


def test_ate_se3_matches_an_independent_umeyama() -> None:
    rng = np.random.default_rng(7)
    ref = lissajous()
    moved = transformed(ref, so3_exp(np.array([-0.4, 0.25, 2.0])), np.array([1.0, 2.0, 3.0]))
    noisy = make_traj(moved.t_ns, moved.positions + rng.normal(0.0, 0.05, moved.positions.shape),
                      rotations_of(moved))

    res = ate(noisy, ref, align="se3")

    # Kabsch/Umeyama without scale, written out: R maximizes Σ bᵢᵀ R aᵢ.
    a = noisy.positions - noisy.positions.mean(axis=0)
    b = ref.positions - ref.positions.mean(axis=0)
    U, _, Vt = np.linalg.svd(a.T @ b)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    t = ref.positions.mean(axis=0) - R @ noisy.positions.mean(axis=0)
    err = np.linalg.norm(noisy.positions @ R.T + t - ref.positions, axis=1)

    assert res.rmse_m == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-9)
    assert res.max_m == pytest.approx(err.max(), rel=1e-9)
    assert res.median_m == pytest.approx(np.median(err), rel=1e-9)
    np.testing.assert_allclose(res.rotation, R, atol=1e-9)
    assert 0.05 < res.rmse_m < 0.1  # ~sqrt(3)·σ, so the noise was not aligned away


def test_posyaw_recovers_yaw_and_translation() -> None:
    ref = lissajous()
    yaw, t = 2.5, np.array([-3.0, 1.0, 0.4])
    # est lives in a frame that (rot_z(yaw), t) maps onto the reference frame.
    est = transformed(ref, rot_z(yaw).T, -rot_z(yaw).T @ t)

    res = ate(est, ref, align="posyaw")

    assert res.rmse_m < 1e-9
    np.testing.assert_allclose(res.rotation, rot_z(yaw), atol=1e-9)
    np.testing.assert_allclose(res.translation, t, atol=1e-9)


def test_posyaw_cannot_beat_se3_and_keeps_roll_pitch() -> None:
    rng = np.random.default_rng(3)
    ref = lissajous()
    tilted = transformed(ref, so3_exp(np.array([0.05, 0.0, 1.0])), np.zeros(3))
    est = make_traj(tilted.t_ns, tilted.positions + rng.normal(0.0, 0.01, tilted.positions.shape),
                    rotations_of(tilted))

    se3 = ate(est, ref, align="se3")
    posyaw = ate(est, ref, align="posyaw")

    assert posyaw.rmse_m > se3.rmse_m  # the 0.05 rad tilt is not removed by a yaw
    np.testing.assert_allclose(posyaw.rotation[2], [0.0, 0.0, 1.0], atol=1e-15)


def test_posyaw_needs_horizontal_motion() -> None:
    z = np.column_stack([np.zeros(10), np.zeros(10), np.linspace(0.0, 2.0, 10)])
    with pytest.raises(ValueError, match="degenerate"):
        posyaw_alignment(z, z + 1.0)


def test_association_respects_max_diff_and_reports_coverage() -> None:
    ref = lissajous(n=401, dt_ns=100_000_000)  # 10 Hz, 40 s

    late = make_traj(ref.t_ns + 20_000_000, ref.positions, rotations_of(ref))
    with pytest.raises(ValueError, match="only 0 estimate poses"):
        ate(late, ref, max_diff_s=0.01)
    assert ate(late, ref, max_diff_s=0.03).num_matched == 401

    slightly_late = make_traj(ref.t_ns + 5_000_000, ref.positions, rotations_of(ref))
    assert ate(slightly_late, ref, max_diff_s=0.01).num_matched == 401

    # The estimate runs from 20 s to 60 s; the reference ends at 40 s.
    shifted = make_traj(ref.t_ns + 20_000_000_000, ref.positions, rotations_of(ref))
    res = ate(shifted, ref, align="none")
    assert res.num_matched == 201
    assert res.coverage == pytest.approx(0.5)
    assert res.t_ns[0] == ref.t_ns[0] + 20_000_000_000


def test_fewer_than_three_matches_is_an_error() -> None:
    ref = lissajous(n=50)
    tail = make_traj(ref.t_ns[-2:], ref.positions[-2:], rotations_of(ref)[-2:])
    with pytest.raises(ValueError, match="need >= 3"):
        ate(tail, ref)
    with pytest.raises(ValueError, match="unknown alignment"):
        ate(ref, ref, align="sim3")  # type: ignore[arg-type]


def drifting_pair(n: int = 30) -> tuple[Trajectory, Trajectory, np.ndarray]:
    """Reference poses 1 m and 1 s apart; each estimated step is the true step times D."""
    t_ns = T0_NS + 1_000_000_000 * np.arange(n, dtype=np.int64)
    p_ref = np.column_stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)])
    R_ref = np.array([so3_exp(np.array([0.0, 0.1 * np.sin(k), 0.3 * k])) for k in range(n)])
    D = np.eye(4)
    D[:3, :3] = so3_exp(np.radians([0.0, 0.0, 0.5]))
    D[:3, 3] = [0.02, 0.0, 0.0]
    Q = [np.block([[R, p[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
         for R, p in zip(R_ref, p_ref)]
    P = [Q[0]]
    for k in range(n - 1):
        P.append(P[-1] @ np.linalg.inv(Q[k]) @ Q[k + 1] @ D)
    P_arr = np.array(P)
    return (make_traj(t_ns, P_arr[:, :3, 3], P_arr[:, :3, :3]),
            make_traj(t_ns, p_ref, R_ref), D)


@pytest.mark.parametrize("unit", ["m", "s"])
def test_rpe_of_constant_drift(unit: str) -> None:
    est, ref, _ = drifting_pair()

    res = rpe(est, ref, delta=1.0, unit=unit)

    assert res["num_pairs"] == 29
    assert res["trans_rmse_m"] == pytest.approx(0.02, abs=1e-9)
    assert res["rot_rmse_deg"] == pytest.approx(0.5, abs=1e-9)
    assert res["delta"] == 1.0 and res["delta_unit"] == unit
    # RPE does not depend on the world frame the estimate is expressed in.
    moved = transformed(est, so3_exp(np.array([0.2, 0.1, -1.0])), np.array([5.0, 0.0, 1.0]))
    assert rpe(moved, ref, delta=1.0, unit=unit)["trans_rmse_m"] == pytest.approx(0.02, abs=1e-9)


def test_rpe_rejects_segments_longer_than_the_run() -> None:
    est, ref, _ = drifting_pair(n=5)
    with pytest.raises(ValueError, match="RPE over 10 m"):
        rpe(est, ref, delta=10.0)
    with pytest.raises(ValueError, match="RPE over 10 s"):
        rpe(est, ref, delta=10.0, unit="s")


def test_latency_stats() -> None:
    stats = latency_stats(np.arange(1, 101, dtype=float))
    assert stats["p50"] == pytest.approx(50.5)
    assert stats["p99"] == pytest.approx(99.01)
    assert stats["max"] == 100.0 and stats["mean"] == pytest.approx(50.5)
    assert all(type(v) is float for v in stats.values())
    assert latency_stats([]) == {"p50": None, "p95": None, "p99": None, "max": None,
                                 "mean": None}


def test_pose_errors_are_in_world_axes_estimate_minus_truth() -> None:
    true_R = rot_z(np.pi / 2)
    est_R = so3_exp(np.array([0.1, 0.0, 0.0])) @ true_R  # tilted about the world x axis
    err = pose_errors(est_R[None], np.array([[1.0, 2.0, 3.0]]), true_R[None],
                      np.array([[1.0, 2.0, 2.5]]))
    # A body-frame (right) perturbation would read [0, -0.1, 0] here instead.
    np.testing.assert_allclose(err, [[0.0, 0.0, 0.5, 0.1, 0.0, 0.0]], atol=1e-12)


def test_nees_of_a_consistent_gaussian_has_mean_dof() -> None:
    rng = np.random.default_rng(11)
    n, k = 2000, 6
    A = rng.normal(size=(n, k, k))
    covs = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(k)
    errors = np.einsum("nij,nj->ni", np.linalg.cholesky(covs), rng.normal(size=(n, k)))

    lo, hi = chi2_band(k, num_runs=n)
    assert lo < float(np.mean(nees(errors, covs))) < hi
    # The band is tight enough to flag a covariance that is too large by a factor of 1.5.
    assert float(np.mean(nees(errors, 1.5 * covs))) < lo


def test_nees_of_a_hand_worked_case() -> None:
    value = nees(np.array([[1.0, 2.0]]), np.array([np.diag([4.0, 1.0])]))
    np.testing.assert_allclose(value, [0.25 + 4.0])
    with pytest.raises(ValueError):
        nees(np.ones((3, 2)), np.ones((3, 3, 3)))


def test_chi2_band() -> None:
    lo, hi = chi2_band(6, num_runs=1)
    assert lo == pytest.approx(1.2373, abs=1e-4) and hi == pytest.approx(14.4494, abs=1e-4)
    lo, hi = chi2_band(3, num_runs=50, num_samples=10)
    assert lo < 3.0 < hi and hi - lo < 0.5


def read_tum(path: Path) -> Trajectory:
    a = np.loadtxt(path)
    return Trajectory(t_ns=np.round(a[:, 0] * 1e9).astype(np.int64), positions=a[:, 1:4],
                      quats_xyzw=a[:, 4:8], velocities=None)


def read_euroc_csv(path: Path) -> Trajectory:
    a = np.loadtxt(path, delimiter=",", comments="#")
    return Trajectory(t_ns=a[:, 0].astype(np.int64), positions=a[:, 1:4],
                      quats_xyzw=a[:, [5, 6, 7, 4]], velocities=None)


def test_openvins_v1_01_against_vicon2gt_reproduces_the_reference_value() -> None:
    est_path = SHARED_DATA / "peers" / "openvins" / "V1_01_easy" / "stamped_traj_estimate.txt"
    gt_path = SHARED_DATA / "euroc" / "V1_01_easy" / "extra" / "groundtruth_vicon2gt_openvins.csv"
    if not (est_path.is_file() and gt_path.is_file()):
        pytest.skip("shared EuRoC data not found (set VIO_SHARED_DATA to the shared data folder)")
    est, gt = read_tum(est_path), read_euroc_csv(gt_path)

    se3 = ate(est, gt, align="se3")
    posyaw = ate(est, gt, align="posyaw")

    assert se3.num_matched == 2760
    assert se3.rmse_m == pytest.approx(0.052, abs=0.002)
    assert posyaw.rmse_m == pytest.approx(0.053, abs=0.002)


@pytest.mark.parametrize("factor", [0.96, 1.0, 1.03])
def test_scale_error_of_a_scaled_moved_copy(factor: float) -> None:
    ref = lissajous()
    R = so3_exp(np.array([0.3, -0.2, 1.1]))
    scaled = make_traj(ref.t_ns, factor * ref.positions, rotations_of(ref))
    est = transformed(scaled, R, np.array([4.0, -2.0, 0.7]))
    assert scale_error(est, ref) == pytest.approx(factor - 1.0, abs=1e-9)
