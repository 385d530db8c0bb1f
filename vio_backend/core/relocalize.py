"""Body pose from an image of already triangulated points (PnP with RANSAC).

After an IMU gap the IMU-predicted pose can be a metre off. Smart factors linearized
there triangulate badly, count as degenerate and pull nothing, so the estimate stays off
for seconds. The tracks that go on across the gap still see points triangulated before
it, in metric scale: a perspective-n-point fit to them puts the keyframe where the
images say it is, and the solve starts from there.
"""
from __future__ import annotations

import cv2
import gtsam
import numpy as np

# Fewer inliers than this and the fit is not trusted (RANSAC on a handful of points can
# agree with an outlier or two).
MIN_INLIERS = 12


def locate(points_W: np.ndarray, xy: np.ndarray, T_BC: np.ndarray, guess_WB: gtsam.Pose3,
           threshold: float) -> tuple[gtsam.Pose3, int] | None:
    """The body pose that projects ``points_W`` onto the normalized image coordinates
    ``xy`` (N x 2), starting from ``guess_WB``, and its number of inliers; None when
    fewer than MIN_INLIERS agree within ``threshold`` (normalized units)."""
    if len(points_W) < MIN_INLIERS:
        return None
    T_WC = guess_WB.matrix() @ T_BC
    R_CW = T_WC[:3, :3].T
    rvec, _ = cv2.Rodrigues(R_CW)
    tvec = -R_CW @ T_WC[:3, 3]
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        np.ascontiguousarray(points_W, dtype=np.float64),
        np.ascontiguousarray(xy, dtype=np.float64), np.eye(3), None,
        rvec.copy(), tvec.reshape(3, 1).copy(), useExtrinsicGuess=True,
        iterationsCount=100, reprojectionError=threshold, confidence=0.999,
        flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inliers is None or len(inliers) < MIN_INLIERS:
        return None
    R_CW, _ = cv2.Rodrigues(rvec)
    T_CW = np.eye(4)
    T_CW[:3, :3], T_CW[:3, 3] = R_CW, tvec.ravel()
    T_WB = np.linalg.inv(T_CW) @ np.linalg.inv(T_BC)
    return gtsam.Pose3(gtsam.Rot3(T_WB[:3, :3]), T_WB[:3, 3]), len(inliers)
