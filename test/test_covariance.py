"""GTSAM [ω; ρ] body-tangent covariance <-> ROS [x y z roll pitch yaw] in odom."""
import gtsam
import numpy as np

from vio_backend.core.covariance import (pose_cov_gtsam_to_ros, pose_cov_ros_to_gtsam,
                                         twist_cov_ros)
from vio_backend.core.geometry import so3_exp


def _random_spd(rng, n):
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def test_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(20):
        R = so3_exp(rng.normal(size=3))
        cov = _random_spd(rng, 6)
        back = pose_cov_ros_to_gtsam(pose_cov_gtsam_to_ros(cov, R), R)
        assert np.allclose(back, cov, atol=1e-12)


def test_hand_worked_case():
    # Body yawed 90 deg about z: body x = odom y, body y = -odom x.
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    sig_wx, sig_wy, sig_wz = 0.01, 0.02, 0.03  # rotation about body x, y, z [rad]
    sig_px, sig_py, sig_pz = 1.0, 2.0, 3.0  # position along body x, y, z [m]
    cov = np.diag(np.square([sig_wx, sig_wy, sig_wz, sig_px, sig_py, sig_pz]))
    ros = pose_cov_gtsam_to_ros(cov, R)
    # odom x is body -y, odom y is body x: variances swap between x and y.
    expected = np.diag(np.square([sig_py, sig_px, sig_pz, sig_wy, sig_wx, sig_wz]))
    assert np.allclose(ros, expected)


def test_matches_sampled_errors_in_published_convention():
    """Sample body-tangent perturbations with GTSAM, measure errors the way the
    consistency evaluation does (δp = p_est − p_true, R_est = Exp(δθ) R_true) and compare
    their covariance with the converted one."""
    rng = np.random.default_rng(7)
    R = so3_exp(np.array([0.3, -1.2, 2.0]))
    truth = gtsam.Pose3(gtsam.Rot3(R), np.array([1.0, 2.0, 3.0]))
    cov = np.diag(np.square([0.02, 0.01, 0.03, 0.05, 0.10, 0.02]))
    cov[0, 4] = cov[4, 0] = 0.3 * 0.02 * 0.10
    L = np.linalg.cholesky(cov)
    errors = []
    for _ in range(20000):
        xi = L @ rng.normal(size=6)
        est = truth.retract(xi)
        dp = est.translation() - truth.translation()
        dtheta = gtsam.Rot3.Logmap(est.rotation().compose(truth.rotation().inverse()))
        errors.append(np.r_[dp, dtheta])
    sample = np.cov(np.array(errors).T)
    ros = pose_cov_gtsam_to_ros(cov, R)
    scale = np.sqrt(np.outer(np.diag(ros), np.diag(ros)))
    # normalized entries have sampling std ~ 1/sqrt(20000) = 0.007; 0.03 is > 4 sigma,
    # while a wrong frame or block order moves them by O(1)
    assert np.abs((sample - ros) / scale).max() < 0.03


def test_twist_covariance_rotates_into_body():
    R = so3_exp(np.array([0.0, 0.0, np.pi / 2]))
    vel_cov = np.diag([1.0, 4.0, 9.0])  # odom x, y, z
    cov = twist_cov_ros(vel_cov, R, np.array([0.1, 0.2, 0.3]))
    # body x is odom y (variance 4), body y is odom -x (variance 1)
    assert np.allclose(np.diag(cov), [4.0, 1.0, 9.0, 0.1, 0.2, 0.3])
