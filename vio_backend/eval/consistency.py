"""Does the published covariance match the error? NEES of the published keyframe poses.

The estimate lives in its own gauge: it starts at yaw 0 and the origin, where the ground
truth is wherever the world frame puts it. Aligning with Umeyama over the whole run would
spread the error and hide drift, so the estimate is aligned once, with the 4-DoF
(yaw + translation) transform that maps its first pose onto the ground truth's; that is
the gauge the estimator's first prior fixes. Roll and pitch are observable and are not
aligned. The covariance is rotated with the estimate, then each keyframe's error
[δp; δθ] (conventions of ``metrics.pose_errors``, the published ROS order) is
normalized by it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..core.geometry import quat_to_rot
from .metrics import nees, pose_errors


@dataclass(frozen=True)
class PublishedPose:
    """One published odometry pose: stamp, R_WB, p_WB, and the 6x6 ROS-order covariance."""

    t_ns: int
    R: np.ndarray
    p: np.ndarray
    cov: np.ndarray


@dataclass(frozen=True)
class NeesResult:
    t_ns: np.ndarray
    pose: np.ndarray  # 6-DoF NEES per keyframe (mean 6 if consistent)
    position: np.ndarray  # 3-DoF (mean 3)
    orientation: np.ndarray  # 3-DoF (mean 3)
    errors: np.ndarray  # (N, 6) [δp; δθ] in the ground-truth frame
    sigmas: np.ndarray  # (N, 6) published standard deviations, same frame

    def summary(self) -> dict[str, float]:
        return {"pose_nees_mean": float(np.mean(self.pose)),
                "position_nees_mean": float(np.mean(self.position)),
                "orientation_nees_mean": float(np.mean(self.orientation)),
                "pose_nees_median": float(np.median(self.pose)),
                "num_poses": int(len(self.pose))}


def _heading(R: np.ndarray, axis: int) -> float:
    """Heading about the world z axis of body axis ``axis`` (column of R_WB)."""
    return float(np.arctan2(R[1, axis], R[0, axis]))


def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def first_pose_alignment(est_R: np.ndarray, est_p: np.ndarray, true_R: np.ndarray,
                         true_p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R_a, t_a), a yaw rotation and translation with R_a·p_est + t_a = p_true at the
    first pose and the first headings equal."""
    axis = int(np.argmin(np.abs(est_R[2])))  # the most horizontal body axis (x is up on EuRoC)
    R_a = _rz(_heading(true_R, axis) - _heading(est_R, axis))
    return R_a, true_p - R_a @ est_p


def pose_nees(published: Sequence[PublishedPose], reference: Any,
              skip_s: float = 0.0) -> NeesResult:
    """NEES of ``published`` against ``reference`` (a trajectory: t_ns, positions,
    quats_xyzw), interpolated at the published stamps. Poses in the first ``skip_s``
    after the first are left out of the result (not out of the alignment)."""
    t = np.array([p.t_ns for p in published], dtype=np.int64)
    inside = (t >= reference.t_ns[0]) & (t <= reference.t_ns[-1])
    if inside.sum() < 2:
        raise ValueError("pose_nees: fewer than two published poses inside the ground truth")
    pubs = [p for p, ok in zip(published, inside) if ok]
    t = t[inside]
    truth = reference.interpolate(t)
    true_R = np.array([quat_to_rot(q) for q in truth.quats_xyzw])
    est_R = np.array([p.R for p in pubs])
    est_p = np.array([p.p for p in pubs])
    R_a, t_a = first_pose_alignment(est_R[0], est_p[0], true_R[0], truth.positions[0])
    aligned_R = np.einsum("ij,njk->nik", R_a, est_R)
    aligned_p = est_p @ R_a.T + t_a
    J = np.zeros((6, 6))
    J[:3, :3] = J[3:, 3:] = R_a
    covs = np.array([J @ p.cov @ J.T for p in pubs])
    errors = pose_errors(aligned_R, aligned_p, true_R, truth.positions)
    keep = t >= t[0] + int(skip_s * 1e9)
    errors, covs, t = errors[keep], covs[keep], t[keep]
    return NeesResult(t, nees(errors, covs), nees(errors[:, :3], covs[:, :3, :3]),
                      nees(errors[:, 3:], covs[:, 3:, 3:]), errors,
                      np.sqrt(np.einsum("nii->ni", covs)))
