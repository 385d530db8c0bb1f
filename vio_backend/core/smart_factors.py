"""Smart projection factors: one per track, the landmark eliminated inside the factor.

The factors use the *pixel* calibration. With normalized coordinates and a unit
calibration, GTSAM's triangulation rank tolerance (compared with singular values in
measurement units) declares every track degenerate, and ZERO_ON_DEGENERACY then silently
removes all vision. So measurements are K·(x, y, 1), the noise is in pixels, and the
thresholds below are pixels too.

Every track's factor is a ``SmartProjectionRigFactor`` over the rig's cameras (cam0 alone,
or cam0 and cam1), each with its own ``body_P_sensor``; each observation names its pose and
its camera, so one keyframe may hold two observations of one point. With one camera it is
the mono smart factor exactly (same error and linearization; ``test_stereo_factors``).
The rig factor linearizes to a Hessian only, so the Jacobian modes keep the mono smart
factor (and one camera).
All cameras share cam0's pixel calibration: observations arrive as normalized coordinates,
so a camera's own focal length would only rescale what one pixel of noise means (by 0.3 %
between EuRoC's two cameras), and the batch triangulation of the gates stays one array
problem.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import chain
from typing import Iterable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from .config import Config
from .rectified import Rectified, rectify
from .tracks import Track, Views
from .triangulation import (STATUS_NAMES, VALID, Observations, Triangulated, leave_one_out,
                            triangulate, whitened_errors)


# (keyframe, camera) -> that camera's rotation and position in the world
Cameras = dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]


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


class SmartFactorBuilder:
    """Builds the factor of a track and checks its observations against an estimate."""

    def __init__(self, cfg: Config) -> None:
        fu, fv, cu, cv = cfg["camera.intrinsics"]
        self.K = gtsam.Cal3_S2(fu, fv, 0.0, cu, cv)
        self.K_mat = cfg.K
        self.sigma = cfg["camera.pixel_sigma"]
        self.noise = gtsam.noiseModel.Isotropic.Sigma(2, self.sigma)
        self.T_BC = cfg.T_BC
        self.rig_T_BC = np.array(cfg.rig_T_BC)  # (cameras, 4, 4), cam0 first
        self.body_P_cams = [gtsam.Pose3(T) for T in self.rig_T_BC]
        self.rig = gtsam.CameraSetPinholePoseCal3_S2()
        for body_P_cam in self.body_P_cams:
            self.rig.push_back(gtsam.PinholePoseCal3_S2(body_P_cam, self.K))
        # both cameras of a landmark's keyframe in one stereo factor (None: not near enough
        # to a rectified pair, or one camera)
        self.rectified: Rectified | None = (
            rectify(self.rig_T_BC[0], self.rig_T_BC[1], self.K_mat, self.sigma)
            if len(self.rig_T_BC) == 2 else None)
        self.params = make_params(cfg)
        self.hessian = cfg["tracks.linearization"] == "HESSIAN"
        # the same thresholds for the gates' own triangulation (triangulation.py)
        self.rank_tolerance = cfg["tracks.rank_tolerance"]
        self.max_distance_m = cfg["tracks.landmark_distance_threshold_m"]
        self.max_error_px = cfg["tracks.dynamic_outlier_rejection_px"]

    def pixels(self, xy: np.ndarray) -> np.ndarray:
        """Normalized image coordinates (N, 2) -> pixels of the ideal (undistorted) pinhole."""
        return np.asarray(xy, dtype=float) @ self.K_mat[:2, :2].T + self.K_mat[:2, 2]

    @property
    def num_cameras(self) -> int:
        return len(self.body_P_cams)

    def build(self, track: Track) -> gtsam.NonlinearFactor:
        """The track's smart factor: the rig factor, or with Jacobian linearization (which
        the rig factor refuses) the mono smart factor; the configuration allows that with
        one camera only."""
        if self.hessian:
            factor = gtsam.SmartProjectionRigFactorPinholePoseCal3_S2(self.noise, self.rig,
                                                                      self.params)
        else:
            factor = gtsam.SmartProjectionPoseFactorCal3_S2(self.noise, self.K,
                                                            self.body_P_cams[0], self.params)
        self.grow(factor, track.uv, track.keyframes, track.cams)
        return factor

    def grow(self, factor: gtsam.NonlinearFactor, uv: list[np.ndarray], keyframes: list[int],
             cams: list[int]) -> None:
        """Add observations to a track's smart factor."""
        if self.hessian:
            for kf, pixel, cam in zip(keyframes, uv, cams):
                factor.add(pixel, X(kf), cam)
        else:
            for kf, pixel in zip(keyframes, uv):
                factor.add(pixel, X(kf))

    def reprojection(self, track: Track, values: gtsam.Values) -> Reprojection:
        """Triangulate the track at ``values`` and whiten each observation's residual."""
        found = self.reprojections([track], self.cameras(values, track.keyframes))
        status = STATUS_NAMES[found.status[0]]
        if found.status[0] != VALID:
            return Reprojection(status, None, np.zeros(0))
        return Reprojection(status, found.points_W[0], found.errors(0),
                            float(found.parallax_deg[0]), float(found.min_range_m[0]))

    def reprojections(self, tracks: list[Track],
                      cameras: Cameras,
                      parallax: bool = True) -> Triangulated:
        """Triangulate every track of ``tracks`` with the cameras of its keyframes
        (``cameras``: (keyframe, camera) -> rotation and position in the world), as the smart
        factors would, and whiten each observation's residual at its track's point
        (``parallax``: with the triangulation angles)."""
        return triangulate(_observations(tracks, cameras), self.K_mat, self.sigma,
                           self.rank_tolerance, self.max_distance_m, self.max_error_px,
                           parallax)

    def culprits(self, tracks: list[Track], cameras: Cameras, gate: float) -> np.ndarray:
        """Per track, the index of the one observation without which it triangulates
        validly with every other observation within ``gate``; -1 where none does (see
        ``triangulation.leave_one_out``)."""
        return leave_one_out(_observations(tracks, cameras), self.K_mat, self.sigma,
                             self.rank_tolerance, self.max_distance_m, self.max_error_px, gate)

    def cameras(self, values: gtsam.Values,
                keyframes: Iterable[int]) -> Cameras:
        """Rotation and position in the world of every camera of the rig at each keyframe's
        pose in ``values``, keyed by (keyframe, camera)."""
        kfs = sorted(set(keyframes))
        poses = [values.atPose3(X(kf)) for kf in kfs]
        out = {}
        for cam in range(self.num_cameras):
            R_WC, p_WC = self.camera_poses(poses, cam)
            out.update({(kf, cam): (R_WC[i], p_WC[i]) for i, kf in enumerate(kfs)})
        return out

    def camera_poses(self, poses_WB: list[gtsam.Pose3],
                     cam: int | np.ndarray = 0) -> tuple[np.ndarray, np.ndarray]:
        """Stacked rotations (M, 3, 3) and positions (M, 3) in the world of camera ``cam``
        (one for all poses, or one per pose) at each pose."""
        R_WB = np.array([p.rotation().matrix() for p in poses_WB]).reshape(-1, 3, 3)
        p_WB = np.array([p.translation() for p in poses_WB]).reshape(-1, 3)
        if np.ndim(cam) == 0:
            T_BC = self.rig_T_BC[int(cam)]
            return R_WB @ T_BC[:3, :3], p_WB + R_WB @ T_BC[:3, 3]
        T_BC = self.rig_T_BC[np.asarray(cam, dtype=int)]
        return R_WB @ T_BC[:, :3, :3], p_WB + (R_WB @ T_BC[:, :3, 3, None])[..., 0]

    def projection(self, track: Track, i: int, landmark: int) -> gtsam.NonlinearFactor:
        """The explicit projection factor of observation ``i`` of ``track``."""
        return gtsam.GenericProjectionFactorCal3_S2(
            track.uv[i], self.noise, X(track.keyframes[i]), landmark, self.K,
            self.body_P_cams[track.cams[i]])

    def landmark_factors(self, track: Track, rows: list[int],
                         landmark: int) -> list[tuple[gtsam.NonlinearFactor, Views]]:
        """The explicit factors of observations ``rows`` of ``track`` on ``landmark``, each
        with the (keyframe, camera) views it holds: one stereo factor for a keyframe's cam0
        and cam1 observations when the rig is rectifiable (see ``rectified``), otherwise
        one projection factor per observation."""
        out: list[tuple[gtsam.NonlinearFactor, Views]] = []
        cam0_row = None  # the row before, if it was a cam0 observation (cam0's comes first)
        for i in rows:
            kf, cam = track.keyframes[i], track.cams[i]
            if (self.rectified is not None and cam == 1 and cam0_row is not None
                    and track.keyframes[cam0_row] == kf):
                factor = self.rectified.factor(track.xy[cam0_row], track.xy[i], X(kf), landmark)
                out[-1] = (factor, ((kf, 0), (kf, 1)))
                cam0_row = None
                continue
            out.append((self.projection(track, i, landmark), ((kf, cam),)))
            cam0_row = i if cam == 0 else None
        return out

    def whitened_errors(self, point_W: np.ndarray, R_WC: np.ndarray, p_WC: np.ndarray,
                        uv: np.ndarray) -> np.ndarray:
        """|h(x) − z| / σ of points (one, or one per camera) seen by M cameras; inf where
        behind one."""
        points = np.broadcast_to(np.asarray(point_W, dtype=float), np.shape(p_WC))
        return whitened_errors(self.K_mat, self.sigma, R_WC, p_WC, points, np.asarray(uv))


def _observations(tracks: list[Track],
                  cameras: Cameras) -> Observations:
    """The observations of ``tracks``, flattened, with the camera of each (``cameras``:
    (keyframe, camera) -> rotation and position in the world)."""
    lengths = [len(t) for t in tracks]
    starts = np.concatenate([[0], np.cumsum(lengths)]).astype(int)
    if starts[-1] == 0:
        return Observations(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 2)), starts)
    # one stacked array per camera, indexed per observation (a dict lookup and a small
    # array per observation cost twice as much on ~1000 observations a keyframe)
    views = list(cameras)
    index = {view: i for i, view in enumerate(views)}
    rows = [index[view] for t in tracks for view in zip(t.keyframes, t.cams)]
    R_WC = np.array([cameras[view][0] for view in views])
    p_WC = np.array([cameras[view][1] for view in views])
    return Observations(R_WC[rows], p_WC[rows],
                        np.array(list(chain.from_iterable(t.uv for t in tracks))), starts)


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
