"""The estimator: IMU samples and feature frames in, keyframe estimates out.

This is the one object every host drives (the rclpy node, the offline replay, the tests),
so the node and the replay cannot drift apart. It owns the order of operations:

1. IMU samples go into a buffer; feature frames wait until the IMU covers their stamp.
2. Before initialization, each frame asks the rest detector about the last IMU window.
   At rest: gravity gives roll and pitch, the mean gyro gives the bias; yaw and position
   start at zero.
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

from .config import Config
from .isam2_backend import Isam2Backend, SolverError
from .keyframes import KeyframeDecision, KeyframePolicy
from .imu_buffer import ImuBuffer
from .preintegration import bridge_params, make_params, preintegrate
from .propagation import ImuPropagator
from .relocalize import locate
from .rest import RestDetector, gravity_aligned_rotation
from .smart_factors import SmartFactorBuilder
from .tracks import Track, TrackManager
from .types import FeatureFrame, ImuSample, NavEstimate, TrackingState

# A new observation of a triangulated track is refused before the solve when it is this
# many times beyond the gate: the IMU-predicted pose is less certain than a solved one.
PREDICTION_GATE_FACTOR = 3.0
# Extra solver iterations for a keyframe that bridges an IMU gap: its prediction can be
# far off (metres after 1 s), and one Gauss-Newton step leaves the next few keyframes off.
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


@dataclass
class EstimatorStats:
    """Counters for diagnostics and metrics; they survive resets."""

    keyframes: int = 0
    frames: int = 0
    frames_waiting_for_imu: int = 0
    frames_without_features: int = 0
    frames_in_imu_gaps: int = 0
    solver_failures: int = 0
    divergences: int = 0
    imu_gaps: int = 0  # bridged or restarted
    imu_gap_restarts: int = 0
    relocalized: int = 0  # keyframes across a gap started from a PnP fit
    resets: int = 0
    outliers_rejected: int = 0
    zero_velocity_updates: int = 0
    tracks_restarted: int = 0
    tracks_to_landmarks: int = 0
    tracks_in_graph: int = 0
    last_solve_ms: float = 0.0
    last_error: str = ""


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
        self.tracks = TrackManager(cfg["tracks.max_observations"])
        self.smart = SmartFactorBuilder(cfg)
        self.pim_params = make_params(cfg)
        self.propagator = ImuPropagator(self.pim_params)
        self.stats = EstimatorStats()
        self.state = TrackingState.WAITING_FOR_REST
        self.reason = "no IMU data yet"
        self._pending: deque[FeatureFrame] = deque()
        self._backend: Backend | None = None
        self._last: _Last | None = None
        self._previous: _Last | None = None  # the state before _last
        self._history: deque[_Last] = deque(maxlen=64)  # recent states: divergence recovery
        self._recovered_at = -1
        self._last_vision_ns: int | None = None
        self._next_index = 0
        self._remove_next: list[int] = []
        self._rest_window_ns = int(cfg["init.rest_window_s"] * 1e9)
        self._reorder_ns = int(cfg["imu.reorder_window_s"] * 1e9)
        gyro_var = (cfg["imu.noise_inflation"] * cfg["imu.gyroscope_noise_density"]) ** 2
        self._gyro_rate_var = gyro_var * cfg["imu.rate_hz"]

    # ------------------------------------------------------------------ inputs
    def add_imu(self, sample: ImuSample) -> list[KeyframeOutput]:
        """Buffer one IMU sample; returns keyframes that became computable."""
        self.imu.add(sample)
        return self._drain()

    def add_features(self, frame: FeatureFrame) -> list[KeyframeOutput]:
        """Queue one image's tracks; it is processed once the IMU covers its stamp."""
        self.stats.frames += 1
        if self._pending and frame.t_ns <= self._pending[-1].t_ns:
            return []  # stale or repeated image: its interval would be empty
        if self._last is not None and frame.t_ns <= self._last.t_ns:
            return []
        self._pending.append(frame)
        return self._drain()

    def reset(self, reason: str) -> None:
        """Forget everything and wait for rest again (time jumped back, or a user asked)."""
        self.stats.resets += 1
        self.imu.clear()
        self.tracks.clear()
        self.policy.reset()
        self._pending.clear()
        self._backend = None
        self._last = None
        self._previous = None
        self._history.clear()
        self._last_vision_ns = None
        self._remove_next = []
        self.state = TrackingState.WAITING_FOR_REST
        self.reason = reason

    @property
    def latest(self) -> _Last | None:
        return self._last

    @property
    def window_size(self) -> int:
        """Keyframe states in the smoother: all since the last start for iSAM2, the window
        for the fixed-lag backend."""
        if self._backend is None:
            return 0
        return sum(1 for key in self._backend.estimate.keys()
                   if gtsam.Symbol(key).chr() == ord("x"))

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
        if self._last is None:
            return self._try_initialize(frame)
        if self.imu.spacing_at(frame.t_ns) > self.cfg["imu.max_gap_s"] * 1e9:
            self.stats.frames_in_imu_gaps += 1
            return None  # no IMU around this image: a keyframe after the gap spans it
        decision = self.policy.decide(frame)
        if not decision.is_keyframe:
            return None
        if len(frame) < self.cfg["keyframe.min_features"] and not self._at_rest(
                self._last.t_ns, frame.t_ns, decision):
            self.stats.frames_without_features += 1
            return None  # bridged by the IMU: the next keyframe's factor spans the gap
        return self._add_keyframe(frame, decision)

    def _try_initialize(self, frame: FeatureFrame) -> KeyframeOutput | None:
        t_ns, acc, gyro = self.imu.samples_since(frame.t_ns - self._rest_window_ns)
        keep = t_ns <= frame.t_ns
        check = self.rest.check(t_ns[keep], acc[keep], gyro[keep])
        if not check.at_rest:
            self.state = TrackingState.WAITING_FOR_REST
            self.reason = f"waiting for the rig to rest: {check.reason}"
            self.imu.consume_until(frame.t_ns - self._rest_window_ns)
            return None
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
        vel_cov = cfg["init.velocity_sigma"] ** 2 * np.eye(3)
        bias_sigmas = np.r_[np.full(3, cfg["init.acc_bias_sigma"]),
                            np.full(3, cfg["init.gyro_bias_sigma"])]
        self._backend = self._backend_factory(cfg)
        self._next_index = 0
        state = _Last(frame.t_ns, pose, np.zeros(3), bias, pose_cov, vel_cov)
        output = self._start_graph(state, bias_sigmas, frame, start, "initialized at rest")
        self.imu.consume_until(frame.t_ns)
        return output

    def _start_graph(self, state: _Last, bias_sigmas: np.ndarray, frame: FeatureFrame | None,
                     start: float, reason: str) -> KeyframeOutput:
        """First keyframe of a (new) graph: priors from ``state``."""
        k = self._next_index
        self._next_index += 1
        factors = gtsam.NonlinearFactorGraph()
        factors.add(gtsam.PriorFactorPose3(X(k), state.pose,
                                           gtsam.noiseModel.Gaussian.Covariance(state.pose_cov)))
        factors.add(gtsam.PriorFactorVector(V(k), state.velocity,
                                            gtsam.noiseModel.Gaussian.Covariance(state.vel_cov)))
        factors.add(gtsam.PriorFactorConstantBias(
            B(k), state.bias, gtsam.noiseModel.Diagonal.Sigmas(bias_sigmas)))
        values = gtsam.Values()
        values.insert(X(k), state.pose)
        values.insert(V(k), state.velocity)
        values.insert(B(k), state.bias)
        self._backend.update(factors, values, self._stamps(k, state.t_ns), [])
        if frame is not None:
            self.policy.accept(frame)
            selected = self.tracks.select(frame, self.cfg["tracks.max_features"])
            self.tracks.observe_keyframe(k, frame, self.smart.pixels(frame.xy), selected)
        features = len(frame) if frame is not None else 0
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
        if self._at_rest(last.t_ns, frame.t_ns, decision):
            self._add_zero_motion(factors, k)

        first_smart = factors.size()
        selected = self.tracks.select(frame, self.cfg["tracks.max_features"])
        uv = self.smart.pixels(frame.xy)
        if not bridged:  # across a gap the prediction is too uncertain to gate with
            self._gate_predicted(frame, uv, selected, pose_k)
        ended = self.tracks.observe_keyframe(k, frame, uv, selected)
        stamps = self._stamps(k, frame.t_ns)
        remove, added = self._track_factor_changes(k, frame.t_ns, ended, pose_k,
                                                   factors, values, stamps)

        solve_start = time.perf_counter()
        try:
            slots = self._backend.update(factors, values, stamps, remove)
            if bridged:  # the prediction across a gap is far off: converge before gating
                self._backend.refine(BRIDGE_ITERATIONS)
        except SolverError as exc:
            return self._recover(frame, str(exc), start)
        solve_ms = (time.perf_counter() - solve_start) * 1e3
        self._next_index += 1
        self._remove_next = []
        for (track, kf), slot in zip(added, slots[first_smart:]):
            if kf is None:
                track.slot = slot
            else:
                track.obs_slots[kf] = slot
            track.in_graph, track.dirty = True, False
        grown = list({id(t): t for t, _ in added}.values())
        self._restart_folded_tracks(grown)
        self.imu.consume_until(frame.t_ns)
        self.policy.accept(frame)
        self._gate_solved([t for t in grown if t.in_graph])
        try:
            reason = f"bridged an IMU gap of {gap_s:.2f} s" if bridged else decision.reason
            output = self._finish(k, frame.t_ns, start, solve_ms, len(frame), reason)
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
        points, xy = [], []
        for i, feature in enumerate(frame.ids):
            track = self.tracks.tracks.get(int(feature))
            if track is not None and track.point_W is not None:
                points.append(track.point_W)
                xy.append(frame.xy[i])
        threshold = self.cfg["tracks.outlier_gate_sigma"] * self.smart.sigma / self.smart.K.fx()
        found = locate(np.asarray(points).reshape(-1, 3), np.asarray(xy).reshape(-1, 2),
                       self.smart.T_BC, pose, threshold)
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
        1 s window alone would lag), and the image features not moving."""
        if not self.cfg["zupt.enabled"] or decision.parallax_px > self.cfg["zupt.max_flow_px"]:
            return False
        t, acc, gyro = self.imu.samples_since(t1_ns - self._rest_window_ns)
        keep = t <= t1_ns
        t, acc, gyro = t[keep], acc[keep], gyro[keep]
        check = self.rest.check(t, acc, gyro)
        if not check.at_rest:
            return False
        recent = t > t0_ns
        if not np.any(recent):
            return False
        return (np.linalg.norm(acc[recent].mean(axis=0) - check.mean_acc) <= self.rest.acc_drift
                and np.linalg.norm(gyro[recent].mean(axis=0) - check.mean_gyro)
                <= self.rest.gyro_drift)

    def _add_zero_motion(self, factors: gtsam.NonlinearFactorGraph, k: int) -> None:
        cfg = self.cfg
        factors.add(gtsam.PriorFactorVector(
            V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, cfg["zupt.velocity_sigma"])))
        sigmas = np.r_[np.full(3, cfg["zupt.rotation_sigma"]), np.full(3, cfg["zupt.position_sigma"])]
        factors.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(),
                                             gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
        self.stats.zero_velocity_updates += 1

    def _track_factor_changes(self, k: int, t_ns: int, ended: list[Track],
                              predicted: gtsam.Pose3, factors: gtsam.NonlinearFactorGraph,
                              values: gtsam.Values, stamps: dict[int, float]
                              ) -> tuple[list[int], list[tuple[Track, int | None]]]:
        """Slots to remove, and (track, keyframe) of every factor appended to ``factors``
        (keyframe None for a smart factor, else the projection factor of that keyframe).

        A smart track in the graph is rebuilt when its observations changed (a new one, or
        an outlier removed); the old factor goes by slot in the same update. Other tracks
        join once ``_ready_to_join``. In a fixed-lag window with the 'landmark' edge
        policy, a smart track about to lose its oldest keyframe to marginalization becomes
        an explicit landmark first (see ``_to_landmark``); a landmark track then gets one
        projection factor per new observation. A track that ended keeps its factors.
        """
        in_window = self._window_keyframes(k)
        leaving = self._leaving_keyframes(t_ns)
        remove = list(self._remove_next)
        added: list[tuple[Track, int | None]] = []
        for track in [t for t in ended if t.in_graph] + list(self.tracks.tracks.values()):
            if track.landmark is not None:
                if track.keyframes and track.keyframes[-1] == k and k not in track.obs_slots:
                    factors.add(self.smart.projection(track, -1, track.landmark))
                    added.append((track, k))
                    stamps[track.landmark] = t_ns * 1e-9
                continue
            if track.in_graph:
                if leaving and track.point_W is not None and leaving & set(track.keyframes):
                    remove.append(track.slot)
                    added += self._to_landmark(track, factors, values, stamps, t_ns)
                elif track.dirty:
                    remove.append(track.slot)
                    if len(track) >= 2:
                        factors.add(self.smart.build(track))
                        added.append((track, None))
                    else:
                        track.in_graph, track.slot = False, None
                continue
            if in_window is not None:
                track.keep_keyframes(in_window)
            if not track.ended and self._ready_to_join(track, k, predicted):
                factors.add(self.smart.build(track))
                added.append((track, None))
        return remove, added

    def _to_landmark(self, track: Track, factors: gtsam.NonlinearFactorGraph,
                     values: gtsam.Values, stamps: dict[int, float],
                     t_ns: int) -> list[tuple[Track, int | None]]:
        """Replace a smart factor by an explicit landmark and one projection factor per
        observation, before its oldest keyframe is marginalized. The marginalization then
        keeps the landmark in the prior's separator, so later observations of the same
        point still link to the old ones; a smart factor would be folded with its point
        and the track would have to start again. The landmark's stamp is that of its
        newest observation: it leaves the window with the last keyframe that saw it."""
        key = gtsam.symbol("l", track.track_id)
        values.insert(key, gtsam.Point3(*track.point_W))
        stamps[key] = t_ns * 1e-9
        track.landmark, track.slot = key, None
        for i in range(len(track)):
            factors.add(self.smart.projection(track, i, key))
        self.stats.tracks_to_landmarks += 1
        return [(track, kf) for kf in track.keyframes]

    def _leaving_keyframes(self, t_ns: int) -> set[int]:
        """Keyframes the window marginalizes in this update (landmark edge policy only)."""
        leaving_keys = getattr(self._backend, "leaving_keys", None)
        if leaving_keys is None or self.cfg["fixed_lag.edge_policy"] != "landmark":
            return set()
        return {gtsam.Symbol(key).index() for key in leaving_keys(t_ns * 1e-9)
                if gtsam.Symbol(key).chr() == ord("x")}

    def _window_keyframes(self, k: int) -> set[int] | None:
        """Keyframes whose pose is still in a fixed-lag window (None: iSAM2 keeps all)."""
        keys = getattr(self._backend, "window_keys", None)
        if keys is None:
            return None
        window = {gtsam.Symbol(key).index() for key in keys if gtsam.Symbol(key).chr() == ord("x")}
        window.add(k)
        return window

    def _restart_folded_tracks(self, touched: list[Track]) -> None:
        """Tracks whose factor a fixed-lag window folded into its prior start afresh
        (``touched``: the tracks of this update, ended ones included)."""
        folded = getattr(self._backend, "folded_slots", None)
        if folded is None:
            return
        estimate = self._backend.estimate
        for track in {id(t): t for t in [*self.tracks.tracks.values(), *touched]}.values():
            if track.landmark is not None:
                for kf in [kf for kf, slot in track.obs_slots.items() if slot in folded]:
                    del track.obs_slots[kf]  # that observation now lives in the prior
                if not estimate.exists(track.landmark):  # the landmark itself left
                    track.restart()
                    self.stats.tracks_restarted += 1
            elif track.in_graph and track.slot in folded:
                track.restart()
                self.stats.tracks_restarted += 1


    def _ready_to_join(self, track: Track, k: int, predicted: gtsam.Pose3) -> bool:
        """Enough observations, a valid triangulation with every observation inside the
        gate (else the worst one is dropped), and enough parallax."""
        if len(track) < self.cfg["tracks.min_observations"]:
            return False
        estimate = self._backend.estimate
        values = gtsam.Values()
        for kf in track.keyframes:
            values.insert(X(kf), predicted if kf == k else estimate.atPose3(X(kf)))
        rep = self.smart.reprojection(track, values)
        if rep.point_W is None:
            return False
        worst = int(np.argmax(rep.whitened))
        if rep.whitened[worst] > self.cfg["tracks.outlier_gate_sigma"]:
            track.remove_observation(track.keyframes[worst])
            self.stats.outliers_rejected += 1
            return False
        # a point next to the cameras is a degenerate triangulation (tiny baseline with a
        # wrong observation), whatever angle it subtends
        return (rep.parallax_deg >= self.cfg["tracks.min_parallax_deg"]
                and rep.min_range_m >= self.cfg["tracks.min_range_m"])

    def _gate_predicted(self, frame: FeatureFrame, uv: np.ndarray, selected: np.ndarray,
                        pose: gtsam.Pose3) -> None:
        """Refuse new observations that are far off their track's triangulated point."""
        gate = self.cfg["tracks.outlier_gate_sigma"] * PREDICTION_GATE_FACTOR
        R_WC, p_WC = self.smart.camera_poses([pose])
        for i in np.flatnonzero(selected):
            track = self.tracks.tracks.get(int(frame.ids[i]))
            if track is None or track.point_W is None:
                continue
            if self.smart.whitened_errors(track.point_W, R_WC, p_WC, uv[i:i + 1])[0] > gate:
                selected[i] = False
                self.stats.outliers_rejected += 1

    def _gate_solved(self, tracks: list[Track]) -> None:
        """After the solve: drop each track's worst observation beyond the gate.

        The track is marked dirty, so the next update replaces its factor; a track left
        with fewer than two observations is removed from the graph.
        """
        gate = self.cfg["tracks.outlier_gate_sigma"]
        estimate = self._backend.estimate
        for track in tracks:
            if track.landmark is not None:
                self._gate_landmark(track, estimate, gate)
                continue
            rep = self.smart.reprojection(track, estimate)
            if rep.point_W is None:
                continue
            track.point_W = rep.point_W
            worst = int(np.argmax(rep.whitened))
            if rep.whitened[worst] > gate:
                track.remove_observation(track.keyframes[worst])
                track.point_W = None
                self.stats.outliers_rejected += 1
                if len(track) < 2:
                    self._remove_next.append(track.slot)
                    track.in_graph, track.slot = False, None

    def _gate_landmark(self, track: Track, estimate: gtsam.Values, gate: float) -> None:
        """The same gate for a landmark track: its worst observation still in the window
        loses its projection factor at the next update."""
        if not estimate.exists(track.landmark):
            return
        track.point_W = np.asarray(estimate.atPoint3(track.landmark))
        live = [i for i, kf in enumerate(track.keyframes) if kf in track.obs_slots]
        if not live:
            return
        R_WC, p_WC = self.smart.camera_poses([estimate.atPose3(X(track.keyframes[i]))
                                              for i in live])
        errors = self.smart.whitened_errors(track.point_W, R_WC, p_WC,
                                            np.asarray([track.uv[i] for i in live]))
        worst = int(np.argmax(errors))
        if errors[worst] > gate:
            kf = track.keyframes[live[worst]]
            self._remove_next.append(track.obs_slots.pop(kf))
            track.remove_observation(kf)
            self.stats.outliers_rejected += 1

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
        self.stats.tracks_in_graph = len(self.tracks.in_graph())
        self._update_state(k, t_ns)
        nav = self.nav_estimate()
        self.propagator.reset(nav, joint)
        return KeyframeOutput(nav, (time.perf_counter() - start) * 1e3, solve_ms,
                              self.stats.tracks_in_graph, features, reason, self.state)

    def _update_state(self, k: int, t_ns: int) -> None:
        """TRACKING while vision constrains the newest state; LOST after a second without."""
        if self.stats.tracks_in_graph > 0:
            self._last_vision_ns = t_ns
        if self.state == TrackingState.RECOVERING and k - self._recovered_at < RECOVERY_KEYFRAMES:
            return
        if self._last_vision_ns is None:
            self.state, self.reason = (TrackingState.INITIALIZING,
                                       "waiting for tracks with enough parallax")
        elif t_ns - self._last_vision_ns > LOST_AFTER_NS:
            self.state, self.reason = TrackingState.LOST, "no usable tracks: IMU only"
        else:
            self.state, self.reason = TrackingState.TRACKING, "tracking"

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
        self.tracks.clear()
        self.policy.reset()
        self._remove_next = []
        self._recovered_at = self._next_index
        try:
            self._backend = self._backend_factory(self.cfg)
            output = self._start_graph(state, bias_sigmas, frame, start, reason)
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
