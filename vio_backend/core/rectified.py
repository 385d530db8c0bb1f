"""One stereo factor for both cameras' observations of a landmark at one keyframe.

In a fixed-lag window, a track that becomes an explicit landmark gets a projection factor
per observation: with two cameras, two per keyframe, and the window holds 2.5 times the
factors of a mono one. GTSAM's ``GenericStereoFactor3D`` takes both observations as one
3-vector (uL, uR, v), but for a rectified pair only: both cameras oriented alike, the
right one displaced along x. A real rig (EuRoC's cameras are 0.8° apart) is made so by
rotating each camera's rays into a common rectified frame: a rotation maps a ray exactly,
so nothing about the point's geometry is approximated.

What is approximated is the noise. Isotropic pixel noise in a camera's own image stays
isotropic in the rotated one to first order in the rotation angle times the field angle,
which is why only rigs within ``RECTIFIED_MAX_DEG`` of rectified get the stereo factor.
In a rectified pair both cameras see the point at the same v, so vL − vR is noise only:
its Jacobian with respect to every state is zero. Keeping their mean, with σ/√2, loses
nothing the estimate could use; the error differs from the pair of projection factors by
a constant (``test_rectified``).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import gtsam
import numpy as np

# Each camera's rotation into the rectified frame at most this large [deg]: at 3°, a
# pixel 45° off-axis is mapped with its noise scaled by about 5 % at worst
RECTIFIED_MAX_DEG = 3.0


@dataclass(frozen=True)
class Rectified:
    """A two-camera rig as a rectified stereo pair: the rotations taking rays of cam0 and
    of cam1 into the rectified frame (``R_RC0``, ``R_RC1``), the left rectified camera's
    pose in the body, and the stereo calibration (cam0's pixels, the rig's baseline)."""

    R_RC0: np.ndarray
    R_RC1: np.ndarray
    body_P_rectified: gtsam.Pose3
    K: gtsam.Cal3_S2Stereo
    noise: gtsam.noiseModel.Base

    def measurement(self, xy0: np.ndarray, xy1: np.ndarray) -> gtsam.StereoPoint2:
        """(uL, uR, v) of a point from its normalized coordinates in cam0 and in cam1."""
        uL, vL = self._pixel(self._rows[0], xy0)
        uR, vR = self._pixel(self._rows[1], xy1)
        return gtsam.StereoPoint2(uL, uR, 0.5 * (vL + vR))

    def factor(self, xy0: np.ndarray, xy1: np.ndarray, pose_key: int,
               landmark_key: int) -> gtsam.NonlinearFactor:
        """The stereo factor of one landmark's cam0 and cam1 observations at one pose."""
        return gtsam.GenericStereoFactor3D(self.measurement(xy0, xy1), self.noise, pose_key,
                                           landmark_key, self.K, self.body_P_rectified)

    @cached_property
    def _rows(self) -> tuple[list[list[float]], list[list[float]]]:
        return self.R_RC0.tolist(), self.R_RC1.tolist()

    def _pixel(self, R: list[list[float]], xy: np.ndarray) -> tuple[float, float]:
        # plain floats: one point at a time, a keyframe's new pairs one by one, where
        # numpy's per-call cost would be most of the work
        x, y = float(xy[0]), float(xy[1])
        (a, b, c), (d, e, f), (g, h, i) = R
        z = g * x + h * y + i
        return (self.K.fx() * (a * x + b * y + c) / z + self.K.px(),
                self.K.fy() * (d * x + e * y + f) / z + self.K.py())


def rectify(T_BC0: np.ndarray, T_BC1: np.ndarray, K: np.ndarray,
            pixel_sigma: float) -> Rectified | None:
    """The rectified pair of two cameras (extrinsics ``T_BC*``, shared pixel calibration
    ``K``), or None when either camera is more than ``RECTIFIED_MAX_DEG`` from it (a
    vertical or verged rig keeps one projection factor per observation).

    The rectified frame's x axis is the baseline (cam0 to cam1); its z axis is the mean of
    the two optical axes, made orthogonal to x, as in Bouguet's rectification."""
    T_C0C1 = np.linalg.inv(T_BC0) @ T_BC1
    baseline = T_C0C1[:3, 3]
    b = float(np.linalg.norm(baseline))
    if b <= 0.0:
        return None
    x = baseline / b
    z = np.array([0.0, 0.0, 1.0]) + T_C0C1[:3, 2]
    z -= (z @ x) * x
    norm = np.linalg.norm(z)
    if norm < 1e-9:
        return None
    z /= norm
    R_C0R = np.column_stack([x, np.cross(z, x), z])
    R_C1R = T_C0C1[:3, :3].T @ R_C0R
    if max(_angle_deg(R_C0R), _angle_deg(R_C1R)) > RECTIFIED_MAX_DEG:
        return None
    T_BR = np.eye(4)
    T_BR[:3, :3] = T_BC0[:3, :3] @ R_C0R
    T_BR[:3, 3] = T_BC0[:3, 3]
    fu, fv, cu, cv = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    sigmas = np.array([pixel_sigma, pixel_sigma, pixel_sigma / np.sqrt(2.0)])
    return Rectified(R_C0R.T, R_C1R.T, gtsam.Pose3(T_BR),
                     gtsam.Cal3_S2Stereo(fu, fv, 0.0, cu, cv, b),
                     gtsam.noiseModel.Diagonal.Sigmas(sigmas))


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
