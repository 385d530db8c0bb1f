"""Smart projection factors: one per track, the landmark eliminated inside the factor.

The factors use the *pixel* calibration. With normalized coordinates and a unit
calibration, GTSAM's triangulation rank tolerance (compared with singular values in
measurement units) declares every track degenerate, and ZERO_ON_DEGENERACY then silently
removes all vision. So measurements are K·(x, y, 1), the noise is in pixels, and the
thresholds below are pixels too.
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from .config import Config
from .tracks import Track


def make_params(cfg: Config) -> gtsam.SmartProjectionParams:
    """Triangulation and linearization settings for every smart factor.

    The 4.3 wheel wraps the two thresholds as floats (older wheels took a bool, so 10.0
    became 1.0); ``test_smart_factors`` pins the effect of the values set here.
    """
    params = gtsam.SmartProjectionParams()
    params.setLinearizationMode(getattr(gtsam.LinearizationMode, cfg["tracks.linearization"]))
    params.setDegeneracyMode(gtsam.DegeneracyMode.ZERO_ON_DEGENERACY)
    params.setRankTolerance(cfg["tracks.rank_tolerance"])
    params.setLandmarkDistanceThreshold(cfg["tracks.landmark_distance_threshold_m"])
    params.setDynamicOutlierRejectionThreshold(cfg["tracks.dynamic_outlier_rejection_px"])
    params.setEnableEPI(False)
    return params


@dataclass(frozen=True)
class Reprojection:
    """Whitened reprojection errors of a track's observations, or why there are none."""

    status: str  # "valid", "degenerate", "behind camera", "far point", "outlier"
    point_W: np.ndarray | None
    whitened: np.ndarray  # |r| / σ per observation, r = h(x) − z
    parallax_deg: float = 0.0  # triangulation angle, see triangulation_angle_deg
    min_range_m: float = 0.0  # distance from the point to the nearest camera centre


_STATUS = {
    gtsam.TriangulationResult.Status.VALID: "valid",
    gtsam.TriangulationResult.Status.DEGENERATE: "degenerate",
    gtsam.TriangulationResult.Status.BEHIND_CAMERA: "behind camera",
    gtsam.TriangulationResult.Status.OUTLIER: "outlier",
    gtsam.TriangulationResult.Status.FAR_POINT: "far point",
}


class SmartFactorBuilder:
    """Builds the factor of a track and checks its observations against an estimate."""

    def __init__(self, cfg: Config) -> None:
        fu, fv, cu, cv = cfg["camera.intrinsics"]
        self.K = gtsam.Cal3_S2(fu, fv, 0.0, cu, cv)
        self.K_mat = cfg.K
        self.sigma = cfg["camera.pixel_sigma"]
        self.noise = gtsam.noiseModel.Isotropic.Sigma(2, self.sigma)
        self.T_BC = cfg.T_BC
        self.body_P_cam = gtsam.Pose3(self.T_BC)
        self.params = make_params(cfg)

    def pixels(self, xy: np.ndarray) -> np.ndarray:
        """Normalized image coordinates (N, 2) -> pixels of the ideal (undistorted) pinhole."""
        return np.asarray(xy, dtype=float) @ self.K_mat[:2, :2].T + self.K_mat[:2, 2]

    def build(self, track: Track) -> gtsam.SmartProjectionPoseFactorCal3_S2:
        factor = gtsam.SmartProjectionPoseFactorCal3_S2(self.noise, self.K, self.body_P_cam,
                                                        self.params)
        for kf, uv in zip(track.keyframes, track.uv):
            factor.add(uv, X(kf))
        return factor

    def reprojection(self, track: Track, values: gtsam.Values) -> Reprojection:
        """Triangulate the track at ``values`` and whiten each observation's residual."""
        factor = self.build(track)
        result = factor.point(values)
        status = _STATUS.get(result.status, str(result.status))
        if not result.valid():
            return Reprojection(status, None, np.zeros(0))
        point = np.asarray(result.get())
        R_WC, p_WC = self.camera_poses([values.atPose3(X(kf)) for kf in track.keyframes])
        return Reprojection(status, point,
                            self.whitened_errors(point, R_WC, p_WC, np.asarray(track.uv)),
                            triangulation_angle_deg(point, p_WC),
                            float(np.linalg.norm(p_WC - point, axis=1).min()))

    def camera_poses(self, poses_WB: list[gtsam.Pose3]) -> tuple[np.ndarray, np.ndarray]:
        """Stacked camera rotations (M, 3, 3) and positions (M, 3) in the world."""
        R_WB = np.array([p.rotation().matrix() for p in poses_WB]).reshape(-1, 3, 3)
        p_WB = np.array([p.translation() for p in poses_WB]).reshape(-1, 3)
        return R_WB @ self.T_BC[:3, :3], p_WB + R_WB @ self.T_BC[:3, 3]

    def projection(self, track: Track, i: int, landmark: int) -> gtsam.NonlinearFactor:
        """The explicit projection factor of observation ``i`` of ``track``."""
        return gtsam.GenericProjectionFactorCal3_S2(
            track.uv[i], self.noise, X(track.keyframes[i]), landmark, self.K, self.body_P_cam)

    def whitened_errors(self, point_W: np.ndarray, R_WC: np.ndarray, p_WC: np.ndarray,
                        uv: np.ndarray) -> np.ndarray:
        """|h(x) − z| / σ of one point seen by M cameras; inf where it is behind one."""
        p_C = np.einsum("mji,mj->mi", R_WC, point_W - p_WC)
        depth = p_C[:, 2]
        safe = np.where(depth > 1e-3, depth, 1.0)
        predicted = (p_C[:, :2] / safe[:, None]) @ self.K_mat[:2, :2].T + self.K_mat[:2, 2]
        errors = np.hypot(*(predicted - uv).T) / self.sigma
        return np.where(depth > 1e-3, errors, np.inf)


def triangulation_angle_deg(point_W: np.ndarray, centers_W: np.ndarray) -> float:
    """Largest angle at the point between the rays to any two camera centres.

    This is the parallax that makes triangulation well conditioned. It is computed from
    the triangulated point, after the outlier gate, so a single wrong observation (which
    would make the raw bearing rays disagree by a lot) cannot pass for parallax, and
    camera rotation (which adds no baseline) never counts.
    """
    rays = np.asarray(centers_W, dtype=float) - point_W
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    cosines = np.clip(rays @ rays.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cosines.min())))
