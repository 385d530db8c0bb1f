"""The estimator: IMU samples and feature frames in, keyframe estimates out.

This is the one object every host drives (the rclpy node, the offline replay, the tests),
so the node and the replay cannot drift apart. It owns the order of operations:

1. IMU samples go into a buffer; feature frames wait until the IMU covers their stamp.
2. Before initialization (``init.mode``), each frame asks the rest detector about the
   last IMU window. At rest: gravity gives roll and pitch, the mean gyro gives the bias;
   yaw and position start at zero. Otherwise the recent frames are kept, and every
   ``init.motion_retry_s`` a start in motion is tried on them (``dynamic_init.py``): the
   graph then starts at the newest frame with priors from the window's marginal.
3. After it, the keyframe policy picks frames. Each keyframe adds a pose, a velocity and a
   bias, one CombinedImuFactor preintegrated from the newest bias estimate, and one smart
   factor per track that has enough observations and parallax.
4. The backend solves; outliers are gated; the newest state and its marginal covariance
   are returned. A solver failure or a divergence rebuilds the graph from the last good
   estimate instead of losing it.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Callable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from . import dynamic_init
from .config import Config
from .effort import Effort, effort_levels
from .extrinsic_check import ExtrinsicCheck
from .isam2_backend import Isam2Backend, SolverError
from .keyframes import BLIND_INTERVAL_NS, KeyframeDecision, KeyframePolicy
from .imu_buffer import ImuBuffer
from .preintegration import bridge_params, make_params, preintegrate
from .propagation import ImuPropagator
from .relocalize import locate
from .rest import RestCheck, RestDetector, gravity_aligned_rotation
from .track_factors import TrackFactors
from .types import (EstimatorStats, FeatureFrame, ImuSample, InitInfo, NavEstimate,
                    TrackingState)

# Extra solver iterations for a keyframe whose prediction can be far off: across an IMU
# gap (metres after 1 s) or a camera gap (keyframes.BLIND_INTERVAL_NS). One Gauss-Newton
# step from it leaves the next few keyframes off.
BRIDGE_ITERATIONS = 4
# After a recovery the state reads RECOVERING for this many keyframes.
RECOVERY_KEYFRAMES = 5
# Without any smart factor in the graph for this long, the estimate is IMU-only: LOST.
LOST_AFTER_NS = 1_000_000_000
# Restart priors: the last good marginal's sigmas times RECOVERY_INFLATION, bounded to
# these ranges (rotation [rad], position [m]; velocity [m/s]), and wider bias priors.
RECOVERY_INFLATION = 3.0
# The upper bounds keep the restarted system well conditioned next to the tight bias
# random walk: absolute position and yaw are unobservable anyway.
RECOVERY_POSE_SIGMAS = (np.r_[np.full(3, 1e-3), np.full(3, 1e-2)],
                        np.r_[np.full(3, 0.05), np.full(3, 0.1)])
RECOVERY_VELOCITY_SIGMAS = (np.full(3, 0.01), np.full(3, 0.3))
RECOVERY_BIAS_INFLATION = 2.0


@dataclass(frozen=True)
class KeyframeOutput:
    """One keyframe's result, with the timing the metrics report."""

    estimate: NavEstimate
    update_ms: float
    solve_ms: float
    tracks_in_graph: int
    features: int
    reason: str  # why this image became a keyframe, or what the estimator recovered from
    state: TrackingState = TrackingState.TRACKING  # the estimator's state after it


Backend = Isam2Backend
BackendFactory = Callable[[Config], Backend]


def default_backend_factory(cfg: Config) -> Backend:
    if cfg["backend"] == "isam2":
        return Isam2Backend(cfg)
    from .fixed_lag_backend import FixedLagBackend  # noqa: PLC0415 - optional backend

    return FixedLagBackend(cfg)


@dataclass
class _Last:
    """The newest solved state, used for prediction and as the recovery point."""

    t_ns: int
    pose: gtsam.Pose3
    velocity: np.ndarray
    bias: gtsam.imuBias.ConstantBias
    pose_cov: np.ndarray
    vel_cov: np.ndarray
    index: int = 0
    joint_cov: np.ndarray | None = None  # 9x9 [pose (body tangent); velocity (world)]


class Estimator:
    """Feed ``add_imu`` and ``add_features`` in any interleaving; read keyframe outputs."""

    def __init__(self, cfg: Config, backend_factory: BackendFactory | None = None) -> None:
        self.cfg = cfg
        self._backend_factory = backend_factory or default_backend_factory
        self.imu = ImuBuffer(retain_ns=int(cfg["init.rest_window_s"] * 1e9),
                             max_acc=cfg["imu.max_acc"], max_gyro=cfg["imu.max_gyro"],
                             max_platform_acc=cfg["imu.max_platform_acc"],
                             gravity=cfg["imu.gravity"],
                             window=max(2, round(0.05 * cfg["imu.rate_hz"])))
        self.rest = RestDetector(cfg)
        self.policy = KeyframePolicy(cfg)
        self.pim_params = make_params(cfg)
        self.propagator = ImuPropagator(self.pim_params)
        self.stats = EstimatorStats()
        self.vision = TrackFactors(cfg, self.stats)
        self.efforts = effort_levels(cfg)
        self.effort: Effort = self.efforts[0]
        self.state = TrackingState.WAITING_FOR_REST
        self.reason = "no IMU data yet"
        self._pending: deque[FeatureFrame] = deque()
        self._backend: Backend | None = None
        self._last: _Last | None = None
        self._previous: _Last | None = None  # the state before _last
        self._history: deque[_Last] = deque(maxlen=64)  # recent states: divergence recovery
        self._recovered_at = -1
        self._last_vision_ns: int | None = None
        self._last_rest_ns: int | None = None  # when a zero-velocity update last landed
        self._next_index = 0
        self._rest_window_ns = int(cfg["init.rest_window_s"] * 1e9)
        # keyframes at rest whose zero-velocity update waits for the rest to hold on
        self._rest_unconfirmed: list[tuple[int, int]] = []
        self._zupt_confirm_ns = int(cfg["zupt.confirm_s"] * 1e9)
        # since when the running graph's rig has been in motion (None: not yet)
        self._moving_since_ns: int | None = None
        self._starved_wait_ns = int(cfg["tracks.starved_wait_s"] * 1e9)
        # while waiting: the recent frames a start in motion is tried on, when it may be
        # tried next, when the wait began and how many tries it took
        self._init_frames: deque[FeatureFrame] = deque()
        self._next_motion_try_ns: int | None = None
        self._waiting_since_ns: int | None = None
        self._motion_attempts = 0
        self._motion_reason = ""
        self.init_info: InitInfo | None = None  # how the running graph was started
        self._reorder_ns = int(cfg["imu.reorder_window_s"] * 1e9)
        self.extrinsic_check = ExtrinsicCheck(cfg.T_BC[:3, :3])
        # images are placed on the IMU's clock: everything after this works in IMU time
        self._time_shift_ns = round(cfg["camera.time_shift_s"] * 1e9)
        gyro_var = (cfg["imu.noise_inflation"] * cfg["imu.gyroscope_noise_density"]) ** 2
        self._gyro_rate_var = gyro_var * cfg["imu.rate_hz"]

    # ------------------------------------------------------------------ inputs
    def add_imu(self, sample: ImuSample) -> list[KeyframeOutput]:
        """Buffer one IMU sample; returns keyframes that became computable."""
        self.imu.add(sample)
        return self._drain()

    def add_features(self, frame: FeatureFrame) -> list[KeyframeOutput]:
        """Queue one image's tracks; it is processed once the IMU covers its stamp, which
        is first put on the IMU's clock (``camera.time_shift_s``).

        The rows of the cameras the rig uses (``cameras.count``) are kept, one per track
        and camera. The vision factors take every camera's rows; what looks at motion in
        the image (rest, keyframe choice, the start in motion, relocalization) takes cam0's.
        """
        self.stats.frames += 1
        if self._time_shift_ns:
            frame = replace(frame, t_ns=frame.t_ns + self._time_shift_ns)
        frame, refused = frame.of_cameras(self.cfg["cameras.count"])
        self.stats.features_refused += refused
        if self._pending and frame.t_ns <= self._pending[-1].t_ns:
            return []  # stale or repeated image: its interval would be empty
        if self._last is not None and frame.t_ns <= self._last.t_ns:
            return []
        self._pending.append(frame)
        return self._drain()

    def reset(self, reason: str) -> None:
        """Forget everything and wait for a start again (time jumped back, or a user
        asked): from rest or from motion, as ``init.mode`` allows."""
        self.stats.resets += 1
        self.imu.clear()
        self.rest.clear()
        self.vision.clear()
        self.policy.reset()
        self._pending.clear()
        self._clear_init_window()
        self.init_info = None
        self._backend = None
        self._last = None
        self._previous = None
        self._history.clear()
        self._last_vision_ns = None
        self._last_rest_ns = None
        self.state = TrackingState.WAITING_FOR_REST
        self.reason = reason

    def set_effort(self, level: int) -> Effort:
        """Work per keyframe at ``level`` of ``effort_levels`` (0: as configured), from the
        next keyframe on; a host that falls behind its inputs lowers it (see effort.py)."""
        self.effort = self.efforts[max(0, min(level, len(self.efforts) - 1))]
        self._apply_effort()
        return self.effort

    def _apply_effort(self) -> None:
        self.vision.max_features = self.effort.max_features
        self.policy.min_interval_ns = int(self.effort.min_keyframe_interval_s * 1e9)
        if self._backend is not None and hasattr(self._backend, "max_iterations"):
            self._backend.max_iterations = self.effort.max_iterations

    @property
    def latest(self) -> _Last | None:
        return self._last

    @property
    def window_size(self) -> int:
        """Keyframe states in the smoother: all since the last start for iSAM2, the window
        for the fixed-lag backend."""
        if self._backend is None:
            return 0
        return self._backend.num_states

    # ------------------------------------------------------------------ processing
    def _drain(self) -> list[KeyframeOutput]:
        out: list[KeyframeOutput] = []
        # an image waits until the IMU is this far past it, so samples that arrive up to
        # that late are still put in order before its interval is integrated
        while self._pending and self.imu.covers(self._pending[0].t_ns + self._reorder_ns):
            result = self._process(self._pending.popleft())
            if result is not None:
                out.append(result)
        self.stats.frames_waiting_for_imu = len(self._pending)
        return out

    def _process(self, frame: FeatureFrame) -> KeyframeOutput | None:
        cam0 = frame.camera(0)
        self._check_extrinsic(cam0)
        self.rest.add_frame(cam0)
        self.vision.watch(frame)
        if self._last is None:
            return self._try_initialize(frame)
        if self.imu.spacing_at(frame.t_ns) > self.cfg["imu.max_gap_s"] * 1e9:
            self.stats.frames_in_imu_gaps += 1
            return None  # no IMU around this image: a keyframe after the gap spans it
        decision = self.policy.decide(cam0)
        if not decision.is_keyframe:
            return None
        if len(cam0) < self.cfg["keyframe.min_features"] and not self._at_rest(
                self._last.t_ns, frame.t_ns, decision):
            self.stats.frames_without_features += 1
            return None  # bridged by the IMU: the next keyframe's factor spans the gap
        return self._add_keyframe(frame, decision)

    def _check_extrinsic(self, cam0: FeatureFrame) -> None:
        """Hand the image and the gyro since the one before to the extrinsic check, until
        it has judged (see ``extrinsic_check``)."""
        check = self.extrinsic_check
        if check.verdict is not None:
            return
        before = check.last_t_ns
        ts = gyro = None
        if before is not None and cam0.t_ns > before:
            try:
                ts, _, gyro = self.imu.window(before, cam0.t_ns)
            except (ValueError, LookupError):
                ts = None
            if ts is not None and np.diff(ts).max() > self.cfg["imu.max_gap_s"] * 1e9:
                ts = None  # samples missing: the rotation between the images is not known
        check.add(cam0, ts, gyro)
        if check.verdict is not None:
            self.stats.extrinsic_check = check.verdict.message

    def _try_initialize(self, frame: FeatureFrame) -> KeyframeOutput | None:
        """Start the graph at ``frame`` from rest or from motion (``init.mode``; 'auto'
        takes whichever is confirmed first, rest being checked first as it is cheap), or
        say why not yet."""
        mode = self.cfg["init.mode"]
        if self._waiting_since_ns is None:
            self._waiting_since_ns = frame.t_ns
        check: RestCheck | None = None
        if mode != "motion":
            t_ns, acc, gyro = self.imu.samples_since(frame.t_ns - self._rest_window_ns)
            keep = t_ns <= frame.t_ns
            check = self.rest.check(t_ns[keep], acc[keep], gyro[keep])
            if check.at_rest:
                return self._start_at_rest(frame, check)
        self._init_frames.append(frame)
        while frame.t_ns - self._init_frames[0].t_ns > dynamic_init.WINDOW_SPAN_NS:
            self._init_frames.popleft()
        motion_reason = ""
        if mode != "rest":
            output, motion_reason = self._try_motion(frame)
            if output is not None:
                return output
        self.state = TrackingState.WAITING_FOR_REST
        if mode == "rest":
            self.reason = f"waiting for the rig to rest: {check.reason}"
        elif mode == "motion":
            self.reason = f"waiting for motion: {motion_reason}"
        else:
            self.reason = f"waiting for motion or rest: {motion_reason}; rest: {check.reason}"
        # the IMU behind the window's oldest frame is still needed by a start in motion
        keep_from = frame.t_ns - self._rest_window_ns
        if mode != "rest":
            keep_from = min(keep_from, self._init_frames[0].t_ns)
        self.imu.consume_until(keep_from)
        return None

    def _start_at_rest(self, frame: FeatureFrame, check: RestCheck) -> KeyframeOutput:
        """The rest start: gravity gives roll and pitch, the mean gyro the bias."""
        start = time.perf_counter()
        cfg = self.cfg
        R = gravity_aligned_rotation(check.mean_acc)
        pose = gtsam.Pose3(gtsam.Rot3(R), np.zeros(3))
        # At rest only the accelerometer bias along gravity is observable: the reading's
        # norm minus g. Left at zero it would read as a vertical acceleration.
        up = check.mean_acc / np.linalg.norm(check.mean_acc)
        acc_bias = (np.linalg.norm(check.mean_acc) - cfg["imu.gravity"]) * up
        bias = gtsam.imuBias.ConstantBias(acc_bias, check.mean_gyro)
        rp, yaw = cfg["init.roll_pitch_sigma"], cfg["init.yaw_position_sigma"]
        rot_cov_world = np.diag([rp**2, rp**2, yaw**2])
        pose_cov = np.zeros((6, 6))
        pose_cov[:3, :3] = R.T @ rot_cov_world @ R  # the prior is in body tangent space
        pose_cov[3:, 3:] = yaw**2 * np.eye(3)
        # the IMU alone cannot tell rest from a slow cruise: then the velocity is loose
        velocity_sigma = cfg["init.velocity_sigma" if check.by_images
                             else "init.imu_only_velocity_sigma"]
        vel_cov = velocity_sigma**2 * np.eye(3)
        bias_sigmas = np.r_[np.full(3, cfg["init.acc_bias_sigma"]),
                            np.full(3, cfg["init.gyro_bias_sigma"])]
        self._backend = self._backend_factory(cfg)
        self._apply_effort()
        self._next_index = 0
        state = _Last(frame.t_ns, pose, np.zeros(3), bias, pose_cov, vel_cov)
        self.init_info = InitInfo("rest" if check.by_images else "rest (IMU only)",
                                  frame.t_ns, self._waited_s(frame))
        output = self._start_graph(state, np.diag(bias_sigmas**2), frame, start,
                                   f"initialized {check.reason}")
        self._clear_init_window()
        self.imu.consume_until(frame.t_ns)
        return output

    def _try_motion(self, frame: FeatureFrame) -> tuple[KeyframeOutput | None, str]:
        """A start in motion over the recent frames, at most every ``init.motion_retry_s``
        once they span ``dynamic_init.MIN_WINDOW_NS``; the output, or why there is none."""
        frames = self._init_frames
        span_ns = frame.t_ns - frames[0].t_ns
        if span_ns < dynamic_init.MIN_WINDOW_NS:
            return None, (f"{span_ns * 1e-9:.1f} s of moving frames of the "
                          f"{dynamic_init.MIN_WINDOW_NS * 1e-9:.1f} s needed")
        if self._next_motion_try_ns is not None and frame.t_ns < self._next_motion_try_ns:
            return None, self._motion_reason
        self._next_motion_try_ns = frame.t_ns + int(self.cfg["init.motion_retry_s"] * 1e9)
        self._motion_attempts += 1
        start = time.perf_counter()
        window = dynamic_init.select_frames(list(frames))
        result = dynamic_init.initialize(window, self.imu, self.cfg)
        if not result.ok:
            self._motion_reason = result.reason
            return None, result.reason
        return self._start_in_motion(frame, window, result, start), result.reason

    def _start_in_motion(self, frame: FeatureFrame, window: list[FeatureFrame],
                         result: dynamic_init.DynamicInit, start: float) -> KeyframeOutput:
        """The graph's first state is the window's newest, with priors from the
        refinement's marginal (pose and velocity blocks, and the bias)."""
        newest = result.states[-1]
        joint = result.joint_cov
        state = _Last(frame.t_ns, newest.pose, newest.velocity, newest.bias, joint[:6, :6],
                      joint[6:, 6:])
        figures = result.figures
        self.init_info = InitInfo(
            "motion", frame.t_ns, self._waited_s(frame), figures.scale, figures.scale_sigma,
            figures.gravity_norm_error, figures.alignment_residual, figures.pair_inliers,
            figures.tracks, (window[-1].t_ns - window[0].t_ns) * 1e-9, self._motion_attempts,
            figures.duration_ms, figures.stereo_pairs)
        self._backend = self._backend_factory(self.cfg)
        self._apply_effort()
        self._next_index = 0
        output = self._start_graph(state, result.bias_cov, frame, start,
                                   f"initialized in motion (scale {figures.scale:.3g}, "
                                   f"sigma {100 * figures.scale_sigma:.0f} %)")
        self._clear_init_window()
        self.imu.consume_until(frame.t_ns)
        return output

    def _waited_s(self, frame: FeatureFrame) -> float:
        since = self._waiting_since_ns if self._waiting_since_ns is not None else frame.t_ns
        return (frame.t_ns - since) * 1e-9

    def _clear_init_window(self) -> None:
        self._init_frames.clear()
        self._next_motion_try_ns = None
        self._waiting_since_ns = None
        self._motion_attempts = 0
        self._motion_reason = ""

    def _start_graph(self, state: _Last, bias_cov: np.ndarray, frame: FeatureFrame | None,
                     start: float, reason: str) -> KeyframeOutput:
        """First keyframe of a (new) graph: priors from ``state`` and the 6x6 bias
        covariance [acc; gyro]. The pose and velocity priors take the two marginal
        blocks; a correlation between them is not carried."""
        k = self._next_index
        self._next_index += 1
        self._rest_unconfirmed.clear()
        self._moving_since_ns = None
        self._last_rest_ns = None
        factors = gtsam.NonlinearFactorGraph()
        factors.add(gtsam.PriorFactorPose3(X(k), state.pose,
                                           gtsam.noiseModel.Gaussian.Covariance(state.pose_cov)))
        factors.add(gtsam.PriorFactorVector(V(k), state.velocity,
                                            gtsam.noiseModel.Gaussian.Covariance(state.vel_cov)))
        factors.add(gtsam.PriorFactorConstantBias(
            B(k), state.bias, gtsam.noiseModel.Gaussian.Covariance(bias_cov)))
        values = gtsam.Values()
        values.insert(X(k), state.pose)
        values.insert(V(k), state.velocity)
        values.insert(B(k), state.bias)
        self._backend.update(factors, values, self._stamps(k, state.t_ns), [])
        if frame is not None:
            self.policy.accept(frame.camera(0))
            self.vision.observe(k, frame)
        features = len(frame.camera(0)) if frame is not None else 0
        return self._finish(k, state.t_ns, start, 0.0, features, reason)

    def _stamps(self, k: int, t_ns: int) -> dict[int, float]:
        t = t_ns * 1e-9
        return {X(k): t, V(k): t, B(k): t}

    def _add_keyframe(self, frame: FeatureFrame,
                      decision: KeyframeDecision) -> KeyframeOutput | None:
        start = time.perf_counter()
        last = self._last
        assert last is not None
        if self._backend is None:  # a recovery that could not rebuild the graph: retry
            return self._recover(frame, self.stats.last_error or "no graph", start)
        k = self._next_index
        ts, acc, gyro = self.imu.window(last.t_ns, frame.t_ns)
        gap_s = float(np.diff(ts).max()) * 1e-9
        params, bridged = self.pim_params, gap_s > self.cfg["imu.max_gap_s"]
        if bridged:
            self.stats.imu_gaps += 1
            if gap_s > self.cfg["imu.max_bridge_s"]:
                return self._recover(frame, f"an IMU gap of {gap_s:.2f} s", start, gap_s)
            params = bridge_params(self.cfg, (frame.t_ns - last.t_ns) * 1e-9, gap_s)
        pim = preintegrate(params, last.bias, ts, acc, gyro)
        predicted = pim.predict(gtsam.NavState(last.pose, last.velocity), last.bias)
        pose_k, velocity_k = predicted.pose(), np.asarray(predicted.velocity())
        if bridged:
            pose_k, velocity_k = self._relocalized(frame, pose_k, velocity_k, ts)
        factors = gtsam.NonlinearFactorGraph()
        factors.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
        values = gtsam.Values()
        values.insert(X(k), pose_k)
        values.insert(V(k), velocity_k)
        values.insert(B(k), last.bias)
        at_rest = self._at_rest(last.t_ns, frame.t_ns, decision)
        for j in self._confirmed_rest(k, frame.t_ns, at_rest):
            self._add_zero_motion(factors, j)
            self._last_rest_ns = frame.t_ns

        first_smart = factors.size()
        # across a gap the prediction is too uncertain to gate new observations with
        ended = self.vision.observe(k, frame, pose=None if bridged else pose_k)
        stamps = self._stamps(k, frame.t_ns)
        # a starved graph may take tracks of lower parallax (see TrackFactors), though not
        # at rest, where parallax is noise, nor before vision first held the state unless
        # the rig has moved tracks.starved_wait_s without: the first tracks after a start
        # at rest set the structure the later ones build on
        if not at_rest and self._moving_since_ns is None:
            self._moving_since_ns = frame.t_ns
        lower_parallax = not at_rest and (
            self._last_vision_ns is not None
            or frame.t_ns - self._moving_since_ns > self._starved_wait_ns)
        changes = self.vision.changes(self._backend, k, frame.t_ns, ended, pose_k,
                                      factors, values, stamps, lower_parallax)

        # after a camera gap the keyframe is predicted by the IMU alone, centimetres off
        # after a second of flight: it is solved to convergence before the post-solve
        # gate, as an IMU gap's is (its observations are still gated on the prediction:
        # without that gate the first solve took what a drifted pose made of the
        # surviving tracks, and on one of the twelve blackouts measured the scale ran away)
        blind = not bridged and frame.t_ns - last.t_ns > BLIND_INTERVAL_NS
        self.stats.camera_gaps += int(blind)
        solve_start = time.perf_counter()
        regularized = getattr(self._backend, "regularized", 0)
        try:
            slots = self._backend.update(factors, values, stamps, changes.remove,
                                         changes.affected())
            if bridged or blind:  # the prediction is far off: converge before gating
                self._backend.refine(BRIDGE_ITERATIONS)
        except SolverError as exc:
            return self._recover(frame, str(exc), start)
        self.stats.solves_regularized += getattr(self._backend, "regularized", 0) - regularized
        solve_ms = (time.perf_counter() - solve_start) * 1e3
        self._next_index += 1
        self.vision.remove_next = []
        self.vision.record_slots(changes.added, slots[first_smart:])
        grown = changes.tracks()
        self.vision.restart_folded(self._backend, grown)
        self.imu.consume_until(frame.t_ns)
        cam0 = frame.camera(0)
        self.policy.accept(cam0)
        self.vision.gate_solved(self._backend, [t for t in grown if t.in_graph])
        try:
            reason = f"bridged an IMU gap of {gap_s:.2f} s" if bridged else decision.reason
            output = self._finish(k, frame.t_ns, start, solve_ms, len(cam0), reason)
        except SolverError as exc:  # the solve worked, its marginal covariance did not
            return self._recover(frame, str(exc), start)
        if self._diverged(output.estimate):
            return self._recover(frame, "divergence: " + self.reason, start)
        return output

    def _relocalized(self, frame: FeatureFrame, pose: gtsam.Pose3, velocity: np.ndarray,
                     t_ns: np.ndarray) -> tuple[gtsam.Pose3, np.ndarray]:
        """Initial pose and velocity for a keyframe across an IMU gap: where the points
        triangulated before the gap say the camera is (PnP), when enough of them agree and
        the fit is within what the gap allows (3 σ of imu.gap_*_sigma), else the IMU's
        prediction. The velocity takes the share of the position correction that an
        acceleration error during the gap would have made: Δv = Δp / (gap/2 + after)."""
        points, xy = self.vision.points_seen(frame)
        smart = self.vision.smart
        threshold = self.cfg["tracks.outlier_gate_sigma"] * smart.sigma / smart.K.fx()
        found = locate(points, xy, smart.T_BC, pose, threshold)
        if found is None:
            return pose, velocity
        located, _ = found
        steps = np.diff(t_ns) * 1e-9
        gap = float(steps.max())
        after = float(steps[int(np.argmax(steps)) + 1:].sum())
        shift = located.translation() - pose.translation()
        turn = np.linalg.norm(gtsam.Rot3.Logmap(pose.rotation().between(located.rotation())))
        if (np.linalg.norm(shift) > 3.0 * self.cfg["imu.gap_acc_sigma"] * gap * (0.5 * gap + after)
                or turn > 3.0 * self.cfg["imu.gap_gyro_sigma"] * gap):
            return pose, velocity
        self.stats.relocalized += 1
        return located, velocity + shift / (0.5 * gap + after)

    def _at_rest(self, t0_ns: int, t1_ns: int, decision: KeyframeDecision) -> bool:
        """Rest over the keyframe interval: IMU window statistics at rest, the interval's own
        means equal to the window's (so the start of a motion ends rest at once, where a
        1 s window alone would lag), and the image features not moving, both over the
        window (the test that starts the graph, with the rotation the gyro measured taken
        out) and since the last keyframe. The IMU alone
        never decides it here: a zero-velocity prior on a cruise ruins the estimate."""
        if not self.cfg["zupt.enabled"] or decision.parallax_px > self.cfg["zupt.max_flow_px"]:
            return False
        t, acc, gyro = self.imu.samples_since(t1_ns - self._rest_window_ns)
        keep = t <= t1_ns
        t, acc, gyro = t[keep], acc[keep], gyro[keep]
        # the gyro bias is estimated by now: the rotation it measured is no motion
        check = self.rest.check(t, acc, gyro,
                                gyro_bias=np.asarray(self._last.bias.gyroscope()))
        if not (check.at_rest and check.by_images):
            return False
        recent = t > t0_ns
        if not np.any(recent):
            return False
        return (np.linalg.norm(acc[recent].mean(axis=0) - check.mean_acc) <= self.rest.acc_drift
                and np.linalg.norm(gyro[recent].mean(axis=0) - check.mean_gyro)
                <= self.rest.gyro_drift)

    def _confirmed_rest(self, k: int, t_ns: int, at_rest: bool) -> list[int]:
        """The keyframes whose rest is now confirmed: every keyframe's rest test since
        each of them, ``zupt.confirm_s`` long, passed. A gentle start of motion passes the
        test for a while (the window's means change little, the features hardly move), and
        a zero velocity imposed then pulls the scale and the accelerometer bias; waiting
        lets the later tests, which see the motion, withdraw it. A keyframe that has left
        the graph since (a restart, or the window moved on) is not updated."""
        if not at_rest:
            self._rest_unconfirmed.clear()
            return []
        self._rest_unconfirmed.append((k, t_ns))
        ready = [j for j, t in self._rest_unconfirmed if t_ns - t >= self._zupt_confirm_ns]
        del self._rest_unconfirmed[:len(ready)]
        return [j for j in ready if j == k or self._in_graph(X(j - 1), X(j))]

    def _in_graph(self, *keys: int) -> bool:
        return self._backend is not None and all(self._backend.estimate.exists(key)
                                                 for key in keys)

    def _add_zero_motion(self, factors: gtsam.NonlinearFactorGraph, k: int) -> None:
        cfg = self.cfg
        factors.add(gtsam.PriorFactorVector(
            V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, cfg["zupt.velocity_sigma"])))
        sigmas = np.r_[np.full(3, cfg["zupt.rotation_sigma"]), np.full(3, cfg["zupt.position_sigma"])]
        factors.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(),
                                             gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
        self.stats.zero_velocity_updates += 1

    def _finish(self, k: int, t_ns: int, start: float, solve_ms: float, features: int,
                reason: str) -> KeyframeOutput:
        estimate = self._backend.estimate
        pose = estimate.atPose3(X(k))
        velocity = np.asarray(estimate.atVector(V(k)))
        bias = estimate.atConstantBias(B(k))
        joint = self._backend.joint_covariance([X(k), V(k)])
        self._previous = self._last
        if self._last is not None:
            self._history.append(self._last)
        self._last = _Last(t_ns, pose, velocity, bias, joint[:6, :6], joint[6:, 6:], k,
                           joint_cov=joint)
        self.stats.keyframes += 1
        self.stats.last_solve_ms = solve_ms
        self.stats.tracks_in_graph = len(self.vision.tracks.in_graph())
        self._update_state(k, t_ns)
        nav = self.nav_estimate()
        self.propagator.reset(nav, joint)
        return KeyframeOutput(nav, (time.perf_counter() - start) * 1e3, solve_ms,
                              self.stats.tracks_in_graph, features, reason, self.state)

    def _update_state(self, k: int, t_ns: int) -> None:
        """TRACKING while vision or a confirmed rest constrains the newest state; LOST after
        a second without either. A rig that stops after moving has no track with parallax
        once its window has moved on, but its zero-velocity updates hold it as well as
        vision would: a robot standing still is not lost (on MH_01 that was 20 s of LOST,
        an error in the diagnostics, for a drone on the floor)."""
        if self.stats.tracks_in_graph > 0:
            self._last_vision_ns = t_ns
        if self.state == TrackingState.RECOVERING and k - self._recovered_at < RECOVERY_KEYFRAMES:
            return
        resting = self._last_rest_ns is not None and t_ns - self._last_rest_ns <= LOST_AFTER_NS
        if self._last_vision_ns is None:
            self.state, self.reason = (TrackingState.INITIALIZING,
                                       "waiting for tracks with enough parallax")
        elif t_ns - self._last_vision_ns <= LOST_AFTER_NS:
            self.state, self.reason = TrackingState.TRACKING, "tracking"
        elif resting:
            self.state, self.reason = TrackingState.TRACKING, "at rest: zero-velocity updates"
        else:
            self.state, self.reason = TrackingState.LOST, "no usable tracks: IMU only"

    def nav_estimate(self) -> NavEstimate:
        """The newest keyframe's state in the core's conventions (see NavEstimate)."""
        last = self._last
        assert last is not None
        omega = np.zeros(3)
        ts, _, gyro = self.imu.samples_since(last.t_ns - 1)
        if len(ts):
            omega = gyro[0] - last.bias.gyroscope()
        return NavEstimate(
            t_ns=last.t_ns, R_WB=last.pose.rotation().matrix(), p_WB=np.asarray(last.pose.translation()),
            v_W=last.velocity, bias_acc=np.asarray(last.bias.accelerometer()),
            bias_gyro=np.asarray(last.bias.gyroscope()), pose_cov=last.pose_cov,
            vel_cov=last.vel_cov, omega_B=omega, keyframe_index=last.index)

    def imu_estimate(self) -> NavEstimate | None:
        """The newest keyframe state propagated to the newest IMU sample (IMU rate)."""
        if self._last is None:
            return None
        return self.propagator.predict(self.imu)

    @property
    def gyro_rate_variance(self) -> float:
        """Variance of one bias-corrected gyro reading [rad²/s²] (for twist covariance)."""
        return self._gyro_rate_var

    # ------------------------------------------------------------------ recovery
    def _diverged(self, est: NavEstimate) -> bool:
        """Beyond physical limits: speed, biases, or a velocity change between keyframes
        that no airframe makes (a burst of bad IMU data shows there first)."""
        cfg = self.cfg
        before = self._previous
        dv = (np.linalg.norm(est.v_W - before.velocity) / max((est.t_ns - before.t_ns) * 1e-9, 1e-3)
              if before is not None else 0.0)
        checks = [
            (dv > cfg["recovery.max_acc"], f"velocity change at {dv:.0f} m/s^2"),
            (np.linalg.norm(est.v_W) > cfg["recovery.max_speed"],
             f"speed {np.linalg.norm(est.v_W):.1f} m/s"),
            (np.linalg.norm(est.bias_acc) > cfg["recovery.max_acc_bias"],
             f"accelerometer bias {np.linalg.norm(est.bias_acc):.2f} m/s^2"),
            (np.linalg.norm(est.bias_gyro) > cfg["recovery.max_gyro_bias"],
             f"gyro bias {np.linalg.norm(est.bias_gyro):.2f} rad/s"),
            (not np.all(np.isfinite(est.pose_cov)), "non-finite covariance"),
        ]
        for bad, why in checks:
            if bad:
                self.reason = why
                return True
        return False

    def _before_anomaly(self) -> _Last:
        """The newest state older than ``recovery.lookback_s`` before the diverged one: a
        burst of bad data is usually fused for a keyframe or two before a limit trips."""
        latest = self._last
        assert latest is not None
        limit = latest.t_ns - int(self.cfg["recovery.lookback_s"] * 1e9)
        older = [state for state in self._history if state.t_ns <= limit]
        return older[-1] if older else (self._history[0] if self._history else latest)

    def _recover(self, frame: FeatureFrame, why: str, start: float,
                 gap_s: float = 0.0) -> KeyframeOutput | None:
        """Rebuild the graph at ``frame`` from the last good state, propagated by the IMU.

        The new graph starts with priors at that state, their covariance the good state's
        marginal inflated (and bounded, so repeated failures cannot compound). Tracks start
        afresh: their old observations refer to keyframes of the old graph. If even the
        rebuilt graph cannot be solved, the propagated state is kept and the next keyframe
        tries again, so the estimate is never dropped. An IMU gap of ``gap_s`` seconds,
        too long to bridge, comes here too: the motion during the gap is unknown, so the
        covariance also grows by what ``imu.gap_acc_sigma`` and ``imu.gap_gyro_sigma``
        allow over it.
        """
        if why.startswith("divergence"):
            self.stats.divergences += 1
            good = self._before_anomaly()
        elif gap_s > 0.0:
            self.stats.imu_gap_restarts += 1
            good = self._last
        else:
            self.stats.solver_failures += 1
            good = self._last
        assert good is not None
        self.stats.last_error = why
        reason = f"recovering from {why}"
        pose, velocity = good.pose, good.velocity
        diverged = why.startswith("divergence")
        if diverged:
            # the IMU of the interval is what drove the state away: do not integrate it
            # again; move at the last good velocity and widen the covariance as for a gap
            gap_s = (frame.t_ns - good.t_ns) * 1e-9
            pose = gtsam.Pose3(pose.rotation(), pose.translation() + velocity * gap_s)
        elif good.t_ns < frame.t_ns:
            ts, acc, gyro = self.imu.window(good.t_ns, frame.t_ns)
            pim = preintegrate(self.pim_params, good.bias, ts, acc, gyro)
            nav = pim.predict(gtsam.NavState(good.pose, good.velocity), good.bias)
            pose, velocity = nav.pose(), np.asarray(nav.velocity())
        pose_cov, vel_cov = good.pose_cov, good.vel_cov
        if gap_s > 0.0:
            acc_sigma, gyro_sigma = self.cfg["imu.gap_acc_sigma"], self.cfg["imu.gap_gyro_sigma"]
            pose_cov = pose_cov + np.diag(np.r_[np.full(3, (gyro_sigma * gap_s) ** 2),
                                                np.full(3, (0.5 * acc_sigma * gap_s**2) ** 2)])
            vel_cov = vel_cov + (acc_sigma * gap_s) ** 2 * np.eye(3)
        state = _Last(frame.t_ns, pose, velocity, good.bias,
                      _bounded(pose_cov, RECOVERY_POSE_SIGMAS),
                      _bounded(vel_cov, RECOVERY_VELOCITY_SIGMAS), good.index)
        bias_sigmas = RECOVERY_BIAS_INFLATION * np.r_[
            np.full(3, self.cfg["init.acc_bias_sigma"]), np.full(3, self.cfg["init.gyro_bias_sigma"])]
        self.vision.clear()
        self.policy.reset()
        self._recovered_at = self._next_index
        try:
            self._backend = self._backend_factory(self.cfg)
            self._apply_effort()
            output = self._start_graph(state, np.diag(bias_sigmas**2), frame, start, reason)
        except SolverError as exc:
            # keep the propagated state, but the solved marginal: the next try inflates
            # from it again instead of compounding
            self._backend = None
            self._last = _Last(state.t_ns, state.pose, state.velocity, state.bias,
                               good.pose_cov, good.vel_cov, state.index)
            self.stats.last_error = f"{why}; rebuilding failed too: {exc}"
            output = None
        self.state, self.reason = TrackingState.RECOVERING, reason
        self.imu.consume_until(frame.t_ns)
        return None if output is None else replace(output, state=self.state)


def _bounded(cov: np.ndarray, sigmas: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """A covariance inflated for a restart, with its sigmas kept inside [low, high]."""
    low, high = sigmas
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None)) if np.all(np.isfinite(cov)) else high
    std = np.clip(RECOVERY_INFLATION * std, low, high)
    return np.diag(std**2)
