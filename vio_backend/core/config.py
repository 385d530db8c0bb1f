"""Estimator configuration: one declarative table of parameters, loaded and validated once.

The same table drives three things, so they cannot disagree: the YAML files under
``config/`` (``vio_backend: ros__parameters: ...``), the rclpy node's parameter
declarations (descriptions, ranges, read-only flags), and start-up validation, which
refuses a bad value by naming the parameter and the reason.

Noise is given as standard deviations or continuous-time noise densities, never as
information; the code converts. Gates are in whitened units (σ).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

NODE_NAME = "vio_backend"


class ConfigError(ValueError):
    """A parameter has a value the estimator cannot run with. The message names it."""

    def __init__(self, name: str, reason: str) -> None:
        super().__init__(f"parameter '{name}': {reason}")
        self.name = name
        self.reason = reason

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        # so that it crosses a process boundary (a worker pool) intact
        return type(self), (self.name, self.reason)


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: dotted name, default, meaning and admissible range."""

    name: str
    default: Any
    description: str
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = True
    length: int | None = None  # for float arrays


def _p(name: str, default: Any, description: str, **kw: Any) -> ParamSpec:
    return ParamSpec(name, default, description, **kw)


# EuRoC MAV calibration (cam0, cam1 and the ADIS16448 IMU), from the dataset's sensor.yaml
# files.
EUROC_T_BC = (
    0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
    0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
    -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
    0.0, 0.0, 0.0, 1.0,
)
EUROC_T_BC1 = (
    0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556,
    0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024,
    -0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038,
    0.0, 0.0, 0.0, 1.0,
)
MAX_CAMERAS = 2

PARAMETERS: tuple[ParamSpec, ...] = (
    _p("backend", "fixed_lag", "Smoother: 'fixed_lag' (sliding window with FEJ "
       "marginalization prior: time and memory per keyframe bounded, the default for a live "
       "node) or 'isam2' (incremental full smoothing: its memory grows with the run, about "
       "0.4 GB a minute at 6-10 keyframes a second).", choices=("isam2", "fixed_lag")),
    # --- IMU noise (Kalibr / EuRoC conventions) ---
    _p("imu.gyroscope_noise_density", 1.6968e-04, "Gyro white noise [rad/s/sqrt(Hz)].", min=0.0),
    _p("imu.accelerometer_noise_density", 2.0e-3, "Accel white noise [m/s^2/sqrt(Hz)].", min=0.0),
    _p("imu.gyroscope_random_walk", 1.9393e-05, "Gyro bias random walk [rad/s^2/sqrt(Hz)].", min=0.0),
    _p("imu.accelerometer_random_walk", 3.0e-3, "Accel bias random walk [m/s^3/sqrt(Hz)].", min=0.0),
    _p("imu.noise_inflation", 5.0, "Factor applied to the two white-noise densities: datasheet "
       "values are an optimistic floor (vibration, unmodelled effects).", min=1.0, max=1000.0),
    _p("imu.random_walk_inflation", 5.0, "Factor applied to the two bias random-walk densities.",
       min=1.0, max=1000.0),
    _p("imu.integration_sigma", 1.0e-4, "Preintegration position integration noise [m/sqrt(s)].",
       min=0.0),
    _p("imu.gravity", 9.81, "Gravity magnitude [m/s^2]; world is z-up, gravity along -z.",
       min=9.0, max=10.5),
    _p("imu.rate_hz", 200.0, "Nominal IMU rate [Hz], used to size buffers and detect gaps.",
       min=1.0, max=10000.0),
    _p("imu.reorder_window_s", 0.05, "An image is processed once the IMU is this far past it, "
       "so samples arriving up to this late are put back in order instead of refused [s].",
       min=0.0, max=1.0),
    _p("imu.max_gap_s", 0.05, "An IMU gap longer than this is bridged (see imu.max_bridge_s) "
       "instead of integrated as ordinary data [s].", min=0.0),
    _p("imu.max_bridge_s", 1.5, "An IMU gap up to this long is bridged: the keyframe factor "
       "across it interpolates the samples on either side, its noise grown by "
       "imu.gap_*_sigma, and the tracks go on. A longer gap restarts the graph from the "
       "IMU-propagated state, its covariance grown the same way [s].", min=0.0, max=10.0),
    _p("imu.max_acc", 80.0, "Samples whose specific force exceeds this are glitches and are "
       "refused (the ADIS16448 saturates at 176) [m/s^2].", min=0.0),
    _p("imu.max_platform_acc", 30.0, "The mean specific force over 50 ms departs from gravity by "
       "less than this on the airframe; a longer burst is refused as a glitch [m/s^2].",
       min=0.0),
    _p("imu.max_gyro", 15.0, "Samples whose rate exceeds this are refused [rad/s].", min=0.0),
    _p("imu.gap_acc_sigma", 2.0, "Unknown acceleration assumed during an IMU gap [m/s^2].",
       min=0.0),
    _p("imu.gap_gyro_sigma", 0.5, "Unknown rotation rate assumed during an IMU gap [rad/s].",
       min=0.0),
    # --- Camera (cam0) ---
    _p("camera.T_BC", list(EUROC_T_BC), "Camera pose in the body frame: 4x4 row-major, maps "
       "camera points into the body frame (EuRoC cam0 T_BS).", length=16),
    _p("camera.intrinsics", [458.654, 457.296, 367.215, 248.375], "Pinhole fu, fv, cu, cv [px].",
       length=4),
    _p("camera.distortion_model", "radtan", "Distortion of raw pixels: radtan (plumb_bob) or "
       "equidistant.", choices=("radtan", "equidistant", "none")),
    _p("camera.distortion_coefficients", [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05],
       "Distortion coefficients (radtan k1 k2 p1 p2; equidistant k1..k4).", length=4),
    _p("camera.resolution", [752.0, 480.0], "Image width, height [px].", length=2),
    _p("camera.pixel_sigma", 1.0, "Feature measurement noise [px].", min=1e-3, max=100.0),
    _p("camera.time_shift_s", 0.0, "Camera clock against the IMU's: an image stamped t_cam "
       "was taken at IMU time t_cam + this (Kalibr's timeshift_cam_imu; one value for a "
       "stereo pair) [s].", min=-0.2, max=0.2),
    _p("cameras.count", 1, "Cameras of the rig the estimator uses: 1 (cam0, camera.*) or 2 "
       "(stereo: cam0 and cam1, camera1.*). Feature rows of other cameras are left out. "
       "A track seen by both cameras of one keyframe triangulates from that keyframe.",
       min=1, max=MAX_CAMERAS),
    # --- Camera 1 (the second camera of a stereo rig; used when cameras.count is 2) ---
    _p("camera1.T_BC", list(EUROC_T_BC1), "cam1 pose in the body frame: 4x4 row-major, maps "
       "cam1 points into the body frame (EuRoC cam1 T_BS).", length=16),
    _p("camera1.intrinsics", [457.587, 456.134, 379.999, 255.238],
       "cam1 pinhole fu, fv, cu, cv [px].", length=4),
    _p("camera1.distortion_model", "radtan", "Distortion of cam1's raw pixels.",
       choices=("radtan", "equidistant", "none")),
    _p("camera1.distortion_coefficients", [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05],
       "cam1 distortion coefficients (radtan k1 k2 p1 p2; equidistant k1..k4).", length=4),
    _p("camera1.resolution", [752.0, 480.0], "cam1 image width, height [px].", length=2),
    # --- Initialization ---
    _p("init.mode", "auto", "How the estimator starts (and restarts after a reset): 'rest' "
       "from a rest the images confirm (or the IMU alone, without images); 'motion' from a "
       "window of moving frames (structure from motion aligned with the IMU); 'auto' from "
       "whichever of the two is confirmed first.", choices=("auto", "rest", "motion")),
    _p("init.motion_retry_s", 0.5, "While waiting, a start in motion is tried at most this "
       "often (each try costs a few hundred ms) [s].", min=0.0, max=10.0),
    _p("init.min_range_lever_arms", 4.0, "A start in motion is refused while the median "
       "distance of the window's points from the camera is below this many lever arms (the "
       "length of camera.T_BC's translation): a slow window can fit a miniature of the "
       "scene, its points a few lever arms away, whose linearized scale sigma looks fine "
       "(0: no such check).", min=0.0, max=1000.0),
    _p("init.rest_window_s", 1.0, "Length of IMU data that must look static before the "
       "estimator initializes from it [s].", min=0.2, max=30.0),
    _p("init.acc_norm_tolerance", 0.25, "At rest the mean specific-force norm is within this "
       "of gravity [m/s^2].", min=0.0),
    _p("init.acc_mean_drift", 0.15, "At rest the mean specific force of the two halves of the "
       "window differs by less than this [m/s^2] (robust to rotor vibration).", min=0.0),
    _p("init.gyro_mean_drift", 0.02, "At rest the mean gyro rate of the two halves of the window "
       "differs by less than this [rad/s].", min=0.0),
    _p("init.gyro_mean_max", 0.25, "At rest the mean gyro rate is below this [rad/s]; it bounds "
       "the gyro bias the detector accepts.", min=0.0),
    _p("init.rest_max_flow_px", 2.0, "When feature frames cover the rest window, rest also "
       "needs the tracks seen in its first and last quarter to have moved less than this "
       "(median, each end a per-track median; in flight after taking out the rotation the "
       "gyro measured) [px of the ideal pinhole]: an IMU cannot tell rest from a slow "
       "cruise. Keep it above the front-end's noise: 1 px of noise "
       "reads about 1.1 px at rest, up to 1.8 px with 30 tracks and 10 % outliers.", min=0.0),
    _p("init.gyro_bias_sigma", 2.0e-3, "Prior sigma of the gyro bias estimated at rest [rad/s].",
       min=1e-6),
    _p("init.acc_bias_sigma", 0.1, "Prior sigma of the accelerometer bias [m/s^2].", min=1e-6),
    _p("init.velocity_sigma", 0.02, "Prior sigma of the initial velocity (at rest) [m/s].",
       min=1e-6),
    _p("init.imu_only_velocity_sigma", 0.5, "Prior sigma of the initial velocity when the "
       "IMU alone found rest (no images over the window): it may be a slow cruise, which "
       "the IMU cannot tell from rest, so a cruise of up to 1 m/s lies within 2 sigma "
       "[m/s].", min=1e-6),
    _p("init.roll_pitch_sigma", 0.01, "Prior sigma of initial roll and pitch [rad].", min=1e-6),
    _p("init.yaw_position_sigma", 1.0e-3, "Prior sigma fixing the gauge: initial yaw [rad] and "
       "position [m].", min=1e-9),
    # --- Zero-velocity update at rest ---
    _p("zupt.enabled", True, "Constrain velocity and motion to zero while the rig rests "
       "(IMU statistics at rest and image features not moving)."),
    _p("zupt.max_flow_px", 3.0, "Median feature displacement since the last keyframe below "
       "which the images agree with rest [px].", min=0.0),
    _p("zupt.velocity_sigma", 0.01, "Sigma of the zero-velocity prior [m/s].", min=1e-6),
    _p("zupt.position_sigma", 0.002, "Sigma of the no-motion position change between two "
       "keyframes at rest [m].", min=1e-6),
    _p("zupt.rotation_sigma", 0.002, "Sigma of the no-motion rotation between two keyframes at "
       "rest [rad].", min=1e-6),
    _p("zupt.confirm_s", 0.5, "A keyframe's zero-velocity update waits until the rest has "
       "held this long after it: the rest test sees a gentle start of motion late, and a "
       "zero velocity imposed on a rig that has begun to move costs the scale (0: at once) "
       "[s].", min=0.0, max=5.0),
    # --- Keyframes ---
    _p("keyframe.min_interval_s", 0.1, "No two keyframes closer than this [s].", min=0.0),
    _p("keyframe.max_interval_s", 0.3, "A keyframe at least this often [s].", min=0.01, max=10.0),
    _p("keyframe.min_parallax_px", 8.0, "Median feature displacement since the last keyframe that "
       "triggers a keyframe [px].", min=0.0),
    _p("keyframe.min_features", 10, "An image with fewer features is not made a keyframe "
       "unless the rig rests: the IMU bridges the gap in one factor (a long chain of "
       "IMU-only keyframes makes the system ill-conditioned).", min=0, max=10000),
    _p("keyframe.min_tracked_ratio", 0.6, "A keyframe is taken when fewer than this fraction of "
       "the last keyframe's tracks are still seen.", min=0.0, max=1.0),
    # --- Feature tracks and smart factors ---
    _p("tracks.max_features", 100, "Tracks used per keyframe (the longest-lived first); the cost "
       "of a solve grows with it.", min=1, max=2000),
    _p("tracks.min_observations", 3, "Keyframe observations a track needs to join the graph.",
       min=2, max=100),
    _p("tracks.min_parallax_deg", 1.0, "Rotation-compensated parallax a track needs to join the "
       "graph [deg]: low-parallax factors linearize badly.", min=0.0, max=90.0),
    _p("tracks.starved_below", 3, "With fewer live tracks than this in the graph and the "
       "rig not at rest (a hover), the candidates with the most parallax "
       "join down to tracks.starved_min_parallax_deg, as many as are missing (0: never).",
       min=0, max=2000),
    _p("tracks.starved_min_parallax_deg", 0.25, "The parallax a track needs to join a starved "
       "graph (tracks.starved_below) [deg].", min=0.0, max=90.0),
    _p("tracks.starved_wait_s", 3.0, "Until vision first held the state after a start, a "
       "starved graph takes lower parallax only after this long in motion: the first tracks "
       "after a rest set the structure the later ones build on, but a sparse front-end's "
       "hover may never reach tracks.min_parallax_deg [s].", min=0.0, max=3600.0),
    _p("tracks.min_range_m", 0.3, "A triangulated point closer than this to a camera is "
       "refused [m].", min=0.0),
    _p("tracks.max_observations", 30, "A track keeps its observations of at most this many "
       "keyframes (both cameras' with stereo); older ones are dropped. Bounds iSAM2's "
       "smart factors, each rebuilt over all its poses at every keyframe.", min=2, max=1000),
    _p("tracks.outlier_gate_sigma", 4.0, "A track joins the graph only with every observation's "
       "whitened reprojection error within this [sigma] (the worst one beyond it is removed "
       "and the track waits); a new observation of a triangulated track is refused before "
       "the solve beyond twice this.", min=0.5),
    _p("tracks.solved_gate_factor", 1.0, "After a solve, an observation in the graph is "
       "removed from its track only beyond this many times tracks.outlier_gate_sigma. Above 1 "
       "it is hysteresis: a solve's small change does not drop what the join check just "
       "accepted (1.5 lowered the ATE on most inputs, but not after a 3 s camera blackout: "
       "README).", min=1.0, max=100.0),
    _p("tracks.landmark_distance_threshold_m", 40.0, "Triangulations farther than this are "
       "treated as degenerate [m].", min=0.1),
    _p("tracks.dynamic_outlier_rejection_px", 10.0, "A track whose worst reprojection error after "
       "triangulation exceeds this is treated as degenerate [px].", min=0.0),
    _p("tracks.linearization", "HESSIAN", "How smart factors linearize: HESSIAN (fastest, "
       "needs CHOLESKY) or JACOBIAN_Q / JACOBIAN_SVD (Jacobian factors, usable with QR).",
       choices=("HESSIAN", "JACOBIAN_Q", "JACOBIAN_SVD")),
    _p("tracks.rank_tolerance", 1.0, "Triangulation rank tolerance (pixel units, since the "
       "factors use the pixel calibration).", min=0.0),
    # --- iSAM2 ---
    _p("isam2.relinearize_threshold", 0.02, "Relinearize a variable when its update exceeds this.",
       min=0.0),
    _p("isam2.relinearize_skip", 1, "Check relinearization every this many updates.", min=1,
       max=1000),
    _p("isam2.factorization", "CHOLESKY", "Linear solver inside iSAM2.", choices=("CHOLESKY", "QR")),
    _p("isam2.find_unused_factor_slots", True, "Reuse the slots of removed factors (keeps the "
       "factor table from growing with every smart-factor update)."),
    # --- Fixed-lag window ---
    _p("fixed_lag.lag_s", 2.0, "Window length [s]: older keyframes are marginalized into the "
       "prior. It counts the time seen: an interval between keyframes longer than 1 s and "
       "than twice keyframe.max_interval_s (images missing) does not count.",
       min=0.05, max=600.0),
    _p("fixed_lag.lag_keyframes", 0, "Window length in keyframes; when > 0 it is used instead "
       "of fixed_lag.lag_s.", min=0, max=10000),
    _p("fixed_lag.max_keyframes", 16, "With fixed_lag.lag_s: at most this many keyframes in "
       "the window (0: no bound). A fast flight makes keyframes at the highest rate, and the "
       "window's dense block, whose elimination grows with the cube of its size, with "
       "them: on V1_03 and V2_03 16 took a fifth off the time at the same ATE.",
       min=0, max=10000),
    _p("fixed_lag.fej", True, "First-estimates Jacobians: the marginalization prior keeps the "
       "Jacobian and point of its creation, and landmarks in it keep that point in every "
       "factor. false is an ablation that relinearizes the prior at the current estimate."),
    _p("fixed_lag.fej_states", "all", "With fixed_lag.fej: which states the prior touches "
       "keep their first estimate as linearization point in every other factor. "
       "'all': landmarks, poses and velocities (no spurious yaw information); "
       "'landmarks': only landmarks (poses and velocities relinearize: the yaw σ shrinks "
       "to 0.3-0.5 of its start; 0.045 instead of 0.048 m ATE on the bundled bag).",
       choices=("landmarks", "all")),
    _p("fixed_lag.edge_policy", "landmark", "A smart factor about to lose its oldest keyframe "
       "to marginalization: 'landmark' turns it into an explicit landmark with projection "
       "factors (the track goes on); 'restart' folds it into the prior and restarts the "
       "track with new observations only.", choices=("landmark", "restart")),
    _p("fixed_lag.max_landmarks", 10000, "With edge_policy 'landmark': at most this many "
       "explicit landmarks in the window; further tracks lose the observations of the "
       "keyframes leaving it. Each landmark joins the prior's dense block.", min=0,
       max=100000),
    _p("fixed_lag.max_smart_observations", 16, "With edge_policy 'landmark': a smart "
       "track holding more observations than this becomes an explicit landmark (its "
       "factor's linearization grows steeply dearer past about 22 observations; a stereo "
       "track holds two per keyframe).", min=2, max=100000),
    _p("fixed_lag.ablation_depth", 20, "With fixed_lag.fej false: how many of the latest "
       "marginalizations the relinearized prior is rebuilt from.", min=1, max=10000),
    _p("fixed_lag.max_iterations", 1, "Levenberg-Marquardt iterations per keyframe.", min=1,
       max=100),
    _p("fixed_lag.relative_error_tol", 1e-4, "Stop iterating when the error decreases by less "
       "than this fraction.", min=0.0, max=1.0),
    # --- Recovery ---
    _p("recovery.max_speed", 20.0, "A speed above this is divergence [m/s].", min=0.1),
    _p("recovery.max_acc", 40.0, "A velocity change between two keyframes faster than this is "
       "divergence [m/s^2].", min=0.1),
    _p("recovery.lookback_s", 0.5, "After a divergence, restart from the newest state at least "
       "this much older than the diverged one [s].", min=0.0, max=10.0),
    _p("recovery.max_acc_bias", 2.0, "An accelerometer bias above this is divergence [m/s^2].",
       min=0.01),
    _p("recovery.max_gyro_bias", 0.5, "A gyro bias above this is divergence [rad/s].", min=0.001),
    # --- Feature input (read by the input adapter: node and replay alike) ---
    _p("features.raw_pixels", False, "Feature tracks carry raw (distorted) pixels: their u, v "
       "channels (or, without those, the points' x, y) are undistorted with the camera model "
       "instead of reading the points as normalized coordinates."),
    _p("features.use_camera_info", True, "With raw pixels: undistort each camera's rows with "
       "the intrinsics of its newest camera_info message (camN/camera_info; until one "
       "arrives, and when false: the camera.* or camera1.* parameters)."),
    _p("features.n_cams", 1, "Cameras encoded in the id channel of unnamed 5-channel (VINS-Mono) "
       "messages: id = feature_id * n_cams + camera.", min=1, max=16),
    # --- ROS 2 node: input queues and outputs ---
    _p("node.max_solve_s", 2.0, "Longest keyframe solve the input queues must bridge [s]: the "
       "GTSAM wrapper holds the GIL during a solve, so no callback runs meanwhile.",
       min=0.01, max=60.0),
    _p("node.queue_margin", 2.0, "Safety factor on the input queue depth: depth = imu.rate_hz * "
       "node.max_solve_s * node.queue_margin.", min=1.0, max=100.0),
    _p("node.max_input_lag_s", 0.5, "When the node processes its inputs this much later than "
       "they arrive (beyond the least delay seen lately), it sheds load: fewer tracks and solver "
       "iterations, then fewer keyframes, level by level; it returns to full effort once it "
       "has caught up [s].", min=0.01, max=60.0),
    _p("node.min_features_under_load", 40, "The fewest tracks per keyframe the node sheds "
       "down to when it lags behind its inputs.", min=5, max=10000),
    _p("node.path_max_poses", 10000, "Keyframes kept in the published path (oldest dropped "
       "first); 0 keeps all.", min=0, max=10_000_000, read_only=False),
    _p("frames.imu", "imu0", "IMU frame name. base_link is the IMU (body) frame; an identity "
       "base_link -> imu transform goes on /tf_static so the sensor frames join the tree "
       "(empty: none)."),
    # --- Output frames (used by the node; here so every host reads the same file) ---
    _p("frames.odom", "odom", "Frame of published poses (header.frame_id)."),
    _p("frames.base_link", "base_link", "Frame of the body (child_frame_id)."),
    _p("frames.publish_tf", True, "Publish odom -> base_link on /tf.", read_only=False),
)

SPECS: dict[str, ParamSpec] = {s.name: s for s in PARAMETERS}


def _check_number(spec: ParamSpec, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ConfigError(spec.name, f"expected a number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not np.isfinite(value):
        raise ConfigError(spec.name, f"must be finite, got {value}")
    if spec.min is not None and value < spec.min:
        raise ConfigError(spec.name, f"must be >= {spec.min}, got {value}")
    if spec.max is not None and value > spec.max:
        raise ConfigError(spec.name, f"must be <= {spec.max}, got {value}")
    return value


def _coerce(spec: ParamSpec, value: Any) -> Any:
    default = spec.default
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(spec.name, f"expected true or false, got {value!r}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(spec.name, f"expected a string, got {value!r}")
        if spec.choices is not None and value not in spec.choices:
            raise ConfigError(spec.name, f"unknown value {value!r}; expected one of "
                                         f"{', '.join(spec.choices)}")
        return value
    if isinstance(default, list):
        if not isinstance(value, (list, tuple, np.ndarray)):
            raise ConfigError(spec.name, f"expected a list of {spec.length} numbers, got {value!r}")
        if spec.length is not None and len(value) != spec.length:
            raise ConfigError(spec.name, f"expected {spec.length} numbers, got {len(value)}")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ConfigError(spec.name, f"expected numbers, got {v!r}")
            if not np.isfinite(float(v)):
                raise ConfigError(spec.name, f"values must be finite, got {v}")
            out.append(float(v))
        return out
    number = _check_number(spec, value)
    if isinstance(default, int):
        if number != int(number):
            raise ConfigError(spec.name, f"expected an integer, got {value!r}")
        return int(number)
    return number


def _check_rigid(name: str, T: np.ndarray) -> None:
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ConfigError(name, f"last row must be [0 0 0 1], got {T[3].tolist()}")
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > 1e-4:
        raise ConfigError(name, f"rotation block is not orthonormal (|R^T R - I| = {err:.2g})")
    if np.linalg.det(R) < 0:
        raise ConfigError(name, "rotation block has determinant -1 (a reflection, not a rotation)")


class Config:
    """Validated parameter values, read by dotted name (``cfg['imu.gravity']``).

    Derived quantities that several modules need (the extrinsic as a matrix, the camera
    matrix) are exposed as properties so every module reads them the same way.
    """

    def __init__(self, values: Mapping[str, Any] | None = None) -> None:
        merged = {s.name: s.default for s in PARAMETERS}
        for name, value in (values or {}).items():
            if name not in SPECS:
                raise ConfigError(name, "unknown parameter")
            merged[name] = value
        self._values = {name: _coerce(SPECS[name], v) for name, v in merged.items()}
        self._validate_relations()

    def _validate_relations(self) -> None:
        for camera in range(self["cameras.count"]):
            prefix = camera_prefix(camera)
            _check_rigid(f"{prefix}.T_BC", self.camera_T_BC(camera))
            fu, fv, cu, cv = self[f"{prefix}.intrinsics"]
            if fu <= 0 or fv <= 0:
                raise ConfigError(f"{prefix}.intrinsics",
                                  f"focal lengths must be > 0, got {fu}, {fv}")
            w, h = self[f"{prefix}.resolution"]
            if w <= 0 or h <= 0:
                raise ConfigError(f"{prefix}.resolution", f"must be > 0, got {w} x {h}")
        if self["cameras.count"] > 1 and self["tracks.linearization"] != "HESSIAN":
            raise ConfigError("tracks.linearization", "a stereo rig's smart factors "
                              "(SmartProjectionRigFactor) linearize to HESSIAN only")
        if self["cameras.count"] > 1:
            baseline = np.linalg.norm(self.camera_T_BC(1)[:3, 3] - self.T_BC[:3, 3])
            if baseline < 1e-3:
                raise ConfigError("camera1.T_BC", f"cam1 sits at cam0 ({baseline * 1e3:.2g} mm "
                                  "apart): a stereo rig needs a baseline")
        if 0 < self["fixed_lag.max_keyframes"] and (
                self["fixed_lag.max_keyframes"] * self["keyframe.min_interval_s"]
                <= self["zupt.confirm_s"]):
            raise ConfigError("fixed_lag.max_keyframes",
                              f"must hold more than zupt.confirm_s ({self['zupt.confirm_s']} s) "
                              f"of keyframes at keyframe.min_interval_s "
                              f"({self['keyframe.min_interval_s']} s)")
        if 0 < self["fixed_lag.lag_keyframes"] < 2:
            raise ConfigError("fixed_lag.lag_keyframes",
                              "must be 0 (use fixed_lag.lag_s) or at least 2")
        if self["tracks.starved_min_parallax_deg"] > self["tracks.min_parallax_deg"]:
            raise ConfigError("tracks.starved_min_parallax_deg",
                              f"must not exceed tracks.min_parallax_deg "
                              f"({self['tracks.min_parallax_deg']})")
        if (self["backend"] == "fixed_lag" and self["fixed_lag.lag_keyframes"] == 0
                and self["zupt.confirm_s"] >= self["fixed_lag.lag_s"]):
            raise ConfigError("zupt.confirm_s", f"must be below fixed_lag.lag_s "
                              f"({self['fixed_lag.lag_s']}): a keyframe marginalized before "
                              "its rest is confirmed never gets its update")
        if self["keyframe.min_interval_s"] > self["keyframe.max_interval_s"]:
            raise ConfigError("keyframe.min_interval_s",
                              f"must not exceed keyframe.max_interval_s "
                              f"({self['keyframe.max_interval_s']})")

    def __getitem__(self, name: str) -> Any:
        return self._values[name]

    def as_dict(self) -> dict[str, Any]:
        return dict(self._values)

    def replace(self, **changes: Any) -> "Config":
        """A copy with some values changed; keys use '__' for '.' (``imu__gravity=9.8``)."""
        values = self.as_dict()
        values.update({k.replace("__", "."): v for k, v in changes.items()})
        return Config(values)

    def with_values(self, changes: Mapping[str, Any]) -> "Config":
        values = self.as_dict()
        values.update(changes)
        return Config(values)

    @property
    def T_BC(self) -> np.ndarray:
        return np.asarray(self["camera.T_BC"], dtype=float).reshape(4, 4)

    def camera_T_BC(self, camera: int) -> np.ndarray:
        """Extrinsic of camera ``camera`` (0: ``camera.*``, 1: ``camera1.*``)."""
        return np.asarray(self[f"{camera_prefix(camera)}.T_BC"], dtype=float).reshape(4, 4)

    def camera_K(self, camera: int) -> np.ndarray:
        fu, fv, cu, cv = self[f"{camera_prefix(camera)}.intrinsics"]
        return np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])

    @property
    def rig_T_BC(self) -> list[np.ndarray]:
        """The extrinsics of the cameras in use (``cameras.count``), cam0 first."""
        return [self.camera_T_BC(c) for c in range(self["cameras.count"])]

    @property
    def K(self) -> np.ndarray:
        fu, fv, cu, cv = self["camera.intrinsics"]
        return np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])

    @property
    def distortion(self) -> np.ndarray:
        return np.asarray(self["camera.distortion_coefficients"], dtype=float)


def camera_prefix(camera: int) -> str:
    """The parameter prefix of camera ``camera``: cam0 keeps the mono name ``camera``."""
    if not 0 <= camera < MAX_CAMERAS:
        raise ValueError(f"camera {camera} is not one of the {MAX_CAMERAS} a rig may have")
    return "camera" if camera == 0 else f"camera{camera}"


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested YAML mapping -> dotted names, as ROS 2 does for nested parameters."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, name + "."))
        else:
            flat[name] = value
    return flat


def parameters_from_yaml(text: str, node_name: str = NODE_NAME) -> dict[str, Any]:
    """Read the ``<node>: ros__parameters:`` block of a ROS 2 parameter file."""
    import yaml

    doc = yaml.safe_load(text) or {}
    if not isinstance(doc, Mapping):
        raise ConfigError("<file>", "not a ROS 2 parameter file (top level is not a mapping)")
    for key in (node_name, f"/{node_name}", "/**"):
        block = doc.get(key)
        if isinstance(block, Mapping) and "ros__parameters" in block:
            params = block["ros__parameters"] or {}
            flat = flatten(params)
            flat.pop("use_sim_time", None)  # declared by rclpy itself, not an estimator value
            return flat
    raise ConfigError("<file>", f"no '{node_name}: ros__parameters:' block")


def load_config(path: str | Path | None = None,
                overrides: Mapping[str, Any] | None = None) -> Config:
    """Load a parameter file (default: the package's EuRoC config) and apply overrides."""
    path = Path(path) if path is not None else default_config_path()
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError("--config", f"cannot read {path}: {exc.strerror or exc}") from exc
    values = parameters_from_yaml(text)
    values.update(overrides or {})
    return Config(values)


def default_config_path(name: str = "euroc.yaml") -> Path:
    """The package's ``config/<name>``: from a source checkout (editable install, tests) or
    from ``share/vio_backend/config`` where pip or colcon installed the data files."""
    import sys

    candidates = [Path(__file__).resolve().parents[2] / "config" / name,
                  Path(sys.prefix) / "share" / NODE_NAME / "config" / name]
    try:  # a colcon install: the ament index knows the share directory
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory(NODE_NAME)) / "config" / name)
    except Exception:  # noqa: BLE001 - no ROS here, or package not in the index
        pass
    for path in candidates:
        if path.is_file():
            return path
    raise ConfigError("--config", f"cannot find the package's config/{name}; pass --config FILE")


def render_yaml(values: Mapping[str, Any], node_name: str = NODE_NAME,
                names: Iterable[str] | None = None) -> str:
    """Write values back as a nested ROS 2 parameter file (used to generate config/*.yaml)."""
    import yaml

    tree: dict[str, Any] = {}
    for name in names or values.keys():
        node = tree
        *parents, leaf = name.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = values[name]
    return yaml.safe_dump({node_name: {"ros__parameters": tree}}, sort_keys=False)
