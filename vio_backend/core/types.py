"""Plain data passed between the hosts (node, replay, tests) and the estimator core.

Everything here is ROS-free and file-free: adapters convert messages into these types and
the estimator's outputs back into messages. Time is integer nanoseconds throughout.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np


@dataclass(frozen=True)
class ImuSample:
    """One IMU reading in the body (= IMU) frame.

    ``acc`` is specific force [m/s²] (reads about +9.81 along "up" at rest); ``gyro`` is
    angular rate [rad/s].
    """

    t_ns: int
    acc: np.ndarray
    gyro: np.ndarray


@dataclass(frozen=True)
class FeatureFrame:
    """The feature tracks observed in one image.

    ``xy`` holds undistorted normalized image coordinates (x/z, y/z), one row per feature;
    ``ids`` the track ids (a track id never reappears once its track ends); ``camera_ids``
    0 for cam0, 1 for cam1.
    """

    t_ns: int
    ids: np.ndarray
    xy: np.ndarray
    camera_ids: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.camera_ids is None:
            object.__setattr__(self, "camera_ids", np.zeros(len(self.ids), dtype=np.int64))
        if not len(self.ids) == len(self.xy) == len(self.camera_ids):
            raise ValueError(f"a feature frame needs one row per feature: {len(self.ids)} ids, "
                             f"{len(self.xy)} points, {len(self.camera_ids)} camera ids")

    def __len__(self) -> int:
        return len(self.ids)

    def of_camera(self, camera: int = 0) -> tuple[FeatureFrame, int]:
        """The rows a monocular estimator can use, and how many others there were.

        Kept: rows of ``camera`` with finite coordinates, the first row of each track id.
        A stereo front-end repeats a point's id for every camera that sees it, and a
        faulty one may repeat an id within one camera; either would give a track two
        observations of one keyframe, which the graph cannot hold.
        """
        xy = np.asarray(self.xy, dtype=float).reshape(len(self), 2)
        ids = np.asarray(self.ids)
        usable = np.flatnonzero((np.asarray(self.camera_ids) == camera)
                                & np.all(np.isfinite(xy), axis=1))
        _, first = np.unique(ids[usable], return_index=True)
        keep = usable[np.sort(first)]
        if len(keep) == len(self):
            return self, 0
        return (FeatureFrame(self.t_ns, ids[keep], xy[keep],
                             np.asarray(self.camera_ids)[keep]), len(self) - len(keep))

    def of_cameras(self, count: int) -> tuple[FeatureFrame, int]:
        """The rows of cameras ``0 .. count - 1`` an estimator with that rig can use, and
        how many others there were: finite coordinates, the first row of each (track id,
        camera). With one camera this is ``of_camera(0)``."""
        if count == 1:
            return self.of_camera(0)
        xy = np.asarray(self.xy, dtype=float).reshape(len(self), 2)
        ids = np.asarray(self.ids, dtype=np.int64)
        cams = np.asarray(self.camera_ids, dtype=np.int64)
        usable = np.flatnonzero((cams >= 0) & (cams < count) & np.all(np.isfinite(xy), axis=1))
        _, first = np.unique(np.stack([ids[usable], cams[usable]], axis=1), axis=0,
                             return_index=True)
        keep = usable[np.sort(first)]
        if len(keep) == len(self):
            return self, 0
        return FeatureFrame(self.t_ns, ids[keep], xy[keep], cams[keep]), len(self) - len(keep)

    def camera(self, camera: int) -> FeatureFrame:
        """The rows of camera ``camera`` (the frame itself when they are all its)."""
        cams = np.asarray(self.camera_ids)
        if camera == 0 and not cams.any():
            return self
        return self.subset(cams == camera)

    def subset(self, keep: np.ndarray) -> FeatureFrame:
        """The rows where ``keep`` (a boolean mask) is true."""
        return FeatureFrame(self.t_ns, np.asarray(self.ids)[keep],
                            np.asarray(self.xy, dtype=float).reshape(len(self), 2)[keep],
                            np.asarray(self.camera_ids)[keep])


class TrackingState(str, Enum):
    """What the estimator is doing, as reported in diagnostics."""

    WAITING_FOR_REST = "waiting for rest"
    INITIALIZING = "initializing"
    TRACKING = "tracking"
    RECOVERING = "recovering"
    LOST = "lost"


@dataclass(frozen=True)
class NavEstimate:
    """The estimate of one state (a keyframe, or an IMU-rate propagation).

    Conventions: ``R_WB``/``p_WB`` give the body pose in the world (odom) frame, ``v_W`` is
    the body velocity in world coordinates. ``pose_cov`` is GTSAM's marginal of the Pose3
    in its body tangent space, order [ω; ρ]; ``vel_cov`` is in world coordinates. Use
    ``vio_backend.core.covariance`` to turn them into ROS's order and frames.
    """

    t_ns: int
    R_WB: np.ndarray
    p_WB: np.ndarray
    v_W: np.ndarray
    bias_acc: np.ndarray
    bias_gyro: np.ndarray
    pose_cov: np.ndarray
    vel_cov: np.ndarray
    omega_B: np.ndarray = field(default_factory=lambda: np.zeros(3))
    keyframe_index: int = -1

    @property
    def v_B(self) -> np.ndarray:
        """Body velocity expressed in the body frame (nav_msgs/Odometry twist semantics)."""
        return self.R_WB.T @ self.v_W


@dataclass
class EstimatorStats:
    """Counters for diagnostics and metrics; they survive resets."""

    keyframes: int = 0
    frames: int = 0
    frames_waiting_for_imu: int = 0
    frames_without_features: int = 0
    frames_in_imu_gaps: int = 0
    solver_failures: int = 0
    solves_regularized: int = 0  # a fixed-lag system not positive definite, solved anyway
    divergences: int = 0
    imu_gaps: int = 0  # bridged or restarted
    imu_gap_restarts: int = 0
    camera_gaps: int = 0  # keyframes over a second after the one before (images missing)
    relocalized: int = 0  # keyframes across a gap started from a PnP fit
    resets: int = 0
    outliers_rejected: int = 0
    zero_velocity_updates: int = 0
    tracks_restarted: int = 0
    tracks_cut: int = 0  # started over: no single observation explained their failure
    features_duplicate: int = 0  # a second track on one spot in an image, left out
    tracks_to_landmarks: int = 0
    tracks_low_parallax: int = 0  # joined a starved fixed-lag window below the usual parallax
    tracks_in_graph: int = 0
    # rows of a feature frame the core left out: another camera's, a repeated id, a
    # non-finite point (the input adapter drops these first, so from a host it stays 0)
    features_refused: int = 0
    last_solve_ms: float = 0.0
    extrinsic_check: str = ""  # the verdict on camera.T_BC's rotation, once judged
    last_error: str = ""


@dataclass(frozen=True)
class InitInfo:
    """How the running graph was started, for diagnostics and metrics.

    ``mode_used`` is "rest", "rest (IMU only)" or "motion"; ``t_ns`` the stamp of the
    first state; ``waited_s`` the time from the first image after the (re)start to it.
    The alignment figures are those of a moving start (None after a rest start): the
    metric scale [m per SfM unit] and its relative sigma from the refinement, the relative
    error of the free linear fit's |g|, the RMS alignment residual, the inliers of the
    two-view pair, the tracks of the window, its length, the attempts it took, and with
    stereo the (point, frame) pairs whose depth set the scale (0: the IMU set it).
    """

    mode_used: str
    t_ns: int
    waited_s: float
    scale: float | None = None
    scale_sigma: float | None = None
    gravity_norm_error: float | None = None
    alignment_residual: float | None = None
    pair_inliers: int | None = None
    tracks: int | None = None
    window_s: float | None = None
    attempts: int | None = None
    duration_ms: float | None = None
    stereo_pairs: int | None = None
