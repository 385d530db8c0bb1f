"""Covariance conventions: GTSAM's body tangent space [ω; ρ] to ROS's [x y z roll pitch yaw].

GTSAM's marginal of a Pose3 is over the right perturbation T·Exp(ξ), ξ = [ω; ρ] in body
axes. nav_msgs/Odometry wants the pose covariance in ``header.frame_id`` (odom): position
error δp = p_est − p_true and orientation error δθ with R_est = Exp(δθ)·R_true, both in
odom axes. To first order δθ = R·ω and δp = R·ρ, so both blocks are rotated by R and the
blocks are swapped. These functions are the only place where that happens.
"""
from __future__ import annotations

import numpy as np

from .types import NavEstimate

# Row i of the ROS vector is element ROS_FROM_GTSAM[i] of the GTSAM vector.
ROS_FROM_GTSAM = np.array([3, 4, 5, 0, 1, 2])


def _rotate_blocks(R: np.ndarray) -> np.ndarray:
    J = np.zeros((6, 6))
    J[:3, :3] = R
    J[3:, 3:] = R
    return J


def pose_cov_gtsam_to_ros(cov_gtsam: np.ndarray, R_WB: np.ndarray) -> np.ndarray:
    """6x6 GTSAM Pose3 marginal (body tangent, [ω; ρ]) -> ROS pose covariance in odom."""
    J = _rotate_blocks(R_WB)
    world = J @ np.asarray(cov_gtsam, dtype=float) @ J.T  # [δθ; δp] in odom axes
    ros = world[np.ix_(ROS_FROM_GTSAM, ROS_FROM_GTSAM)]
    return 0.5 * (ros + ros.T)


def pose_cov_ros_to_gtsam(cov_ros: np.ndarray, R_WB: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_cov_gtsam_to_ros`."""
    inv = np.argsort(ROS_FROM_GTSAM)
    world = np.asarray(cov_ros, dtype=float)[np.ix_(inv, inv)]
    J = _rotate_blocks(R_WB)
    gtsam_cov = J.T @ world @ J
    return 0.5 * (gtsam_cov + gtsam_cov.T)


def twist_cov_ros(vel_cov_W: np.ndarray, R_WB: np.ndarray, gyro_var: np.ndarray) -> np.ndarray:
    """ROS twist covariance in the body frame (``child_frame_id``).

    Linear block: the world-frame velocity marginal rotated into the body, v_B = Rᵀ v_W.
    Angular block: the variance of the bias-corrected gyro rate (white noise at the IMU
    rate plus the bias marginal), passed in as a 3-vector or 3x3 matrix.
    """
    cov = np.zeros((6, 6))
    cov[:3, :3] = R_WB.T @ np.asarray(vel_cov_W, dtype=float) @ R_WB
    g = np.asarray(gyro_var, dtype=float)
    cov[3:, 3:] = np.diag(g) if g.ndim == 1 else g
    return 0.5 * (cov + cov.T)


def odometry_covariances(est: NavEstimate, gyro_rate_var: float) -> tuple[np.ndarray, np.ndarray]:
    """(pose, twist) covariances of an estimate, both 6x6 in ROS order and frames."""
    pose = pose_cov_gtsam_to_ros(est.pose_cov, est.R_WB)
    twist = twist_cov_ros(est.vel_cov, est.R_WB, np.full(3, gyro_rate_var))
    return pose, twist
