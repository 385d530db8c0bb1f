"""Smooth synthetic rig motion with exact (analytic) derivatives, for IMU synthesis.

The IMU must be the exact derivative of the ground truth, or an estimator's error would be
partly the simulator's: so position, velocity, acceleration, orientation and body angular
rate are all closed-form, with no finite differences.

Shape of the motion:

- a static start (``static_s``) and then a smooth ramp into motion: every moving part is
  multiplied by a quintic smoothstep envelope e(τ), so p'' = e''f + 2e'f' + ef'' is
  continuous and starts from zero;
- position: a centre plus sums of sinusoids per axis (room scale, ~1–1.5 m/s);
- orientation: R_WB = Rz(ψ) Ry(θ) Rx(φ) · R_MOUNT with yaw/pitch/roll sinusoids. The mount
  makes the body (IMU) x axis point up, as on the EuRoC MAV (a static EuRoC IMU reads about
  +9.8 on x); EuRoC's cam0 looks along body z, so the camera looks horizontally and yaw
  sweeps it across the walls;
- an optional cruise: a constant velocity added over the ramp (a corridor flight);
- an optional rest in the middle, made by warping time: the motion runs on τ(t) with
  τ' = 1 − r(t), where r rises smoothly to 1 for the rest and falls back; while r = 1 the
  rig is exactly still.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

NS_PER_S = 10**9
# An arbitrary but realistic epoch for synthetic stamps (2020-09-13), so stamps look like
# recorded ones and nothing relies on t = 0.
SYNTHETIC_EPOCH_NS = 1_600_000_000 * NS_PER_S

# Columns are the body axes in world coordinates: x up, y = -world y, z = world x (forward).
R_MOUNT = np.array([[0.0, 0.0, 1.0],
                    [0.0, -1.0, 0.0],
                    [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class Sinusoid:
    """amplitude · sin(2π·freq_hz·τ + phase)."""

    amplitude: float
    freq_hz: float
    phase: float = 0.0


Terms = tuple[Sinusoid, ...]


@dataclass(frozen=True)
class MotionSpec:
    """Parameters of the synthetic motion. The defaults stay within 2 m of the centre of a
    10 m x 10 m x 4 m room (floor at z = 0), at up to 1.5 m/s and 1.1 rad/s, while yaw
    sweeps the camera across the walls."""

    static_s: float = 3.0
    ramp_s: float = 4.0
    center: tuple[float, float, float] = (0.0, 0.0, 1.5)
    x: Terms = (Sinusoid(1.7, 0.07), Sinusoid(0.25, 0.19, 1.0))
    y: Terms = (Sinusoid(1.4, 0.09, 0.5), Sinusoid(0.2, 0.25, 2.0))
    z: Terms = (Sinusoid(0.35, 0.17, 0.3),)
    yaw0: float = 0.0
    yaw: Terms = (Sinusoid(2.2, 0.035), Sinusoid(0.35, 0.13, 1.2))
    pitch: Terms = (Sinusoid(0.12, 0.19, 0.4),)
    roll: Terms = (Sinusoid(0.10, 0.23, 0.9),)
    rest: tuple[float, float] | None = None  # (start_s, duration_s) of a rest, if any
    # a constant world velocity [m/s] on top of the sinusoids, reached over the ramp: a
    # cruise down a corridor, where the IMU sees no acceleration (scale is not observed)
    cruise: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rest_transition_s: float = 1.5


def flight(speed_scale: float = 1.0, rotation_scale: float = 1.0,
           moving_start: bool = False, static_s: float = MotionSpec.static_s) -> MotionSpec:
    """The default room flight with its positions scaled by ``speed_scale`` (speed and
    acceleration scale with them; 1 is up to about 1.5 m/s) and its yaw, pitch and roll
    swings by ``rotation_scale`` (1 is up to about 1.1 rad/s). ``moving_start`` puts the
    ramp before t = 0, so the first sample is already in full motion (``static_s`` 0 is
    not that: it ramps up from rest over ``ramp_s``)."""
    spec = MotionSpec(static_s=-MotionSpec.ramp_s if moving_start else static_s)

    def scaled(terms: Terms, factor: float) -> Terms:
        return tuple(replace(term, amplitude=term.amplitude * factor) for term in terms)

    return replace(spec, x=scaled(spec.x, speed_scale), y=scaled(spec.y, speed_scale),
                   z=scaled(spec.z, speed_scale), yaw=scaled(spec.yaw, rotation_scale),
                   pitch=scaled(spec.pitch, rotation_scale),
                   roll=scaled(spec.roll, rotation_scale))


@dataclass(frozen=True)
class KinematicState:
    """Exact state at N instants: world position/velocity/acceleration, R_WB, and the body
    angular rate ω_B = vee(R_WBᵀ Ṙ_WB)."""

    t_ns: np.ndarray
    p_W: np.ndarray
    v_W: np.ndarray
    a_W: np.ndarray
    R_WB: np.ndarray
    omega_B: np.ndarray


def regular_stamps(t_start_ns: int, t_end_ns: int, rate_hz: float) -> np.ndarray:
    """Stamps t_start + round(k·1e9/rate) within [t_start, t_end] (rounding does not drift)."""
    period = NS_PER_S / rate_hz
    n = int(np.floor((t_end_ns - t_start_ns) / period + 1e-9)) + 1
    return t_start_ns + np.round(np.arange(n) * period).astype(np.int64)


def _sinusoids(terms: Terms, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Value and first two derivatives of a sum of sinusoids."""
    f = np.zeros_like(tau)
    df = np.zeros_like(tau)
    ddf = np.zeros_like(tau)
    for s in terms:
        w = 2.0 * np.pi * s.freq_hz
        arg = w * tau + s.phase
        f += s.amplitude * np.sin(arg)
        df += s.amplitude * w * np.cos(arg)
        ddf -= s.amplitude * w * w * np.sin(arg)
    return f, df, ddf


def _smoothstep(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic smoothstep 10x³ − 15x⁴ + 6x⁵ on [0, 1] (0 before, 1 after) and derivatives."""
    inside = (x > 0.0) & (x < 1.0)
    s = np.clip(x, 0.0, 1.0)
    e = s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
    de = np.where(inside, 30.0 * s * s * (1.0 - s) ** 2, 0.0)
    dde = np.where(inside, 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s), 0.0)
    return e, de, dde


def _smoothstep_integral(x: np.ndarray) -> np.ndarray:
    """∫₀ˣ smoothstep: x⁶ − 3x⁵ + 2.5x⁴ on [0, 1], continued linearly (slope 1) after."""
    s = np.clip(x, 0.0, 1.0)
    return s**4 * (2.5 - 3.0 * s + s * s) + np.maximum(x - 1.0, 0.0)


def _rot_z(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, i = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, o], -1), np.stack([s, c, o], -1),
                     np.stack([o, o, i], -1)], axis=1)


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, i = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, o, s], -1), np.stack([o, i, o], -1),
                     np.stack([-s, o, c], -1)], axis=1)


def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, i = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([i, o, o], -1), np.stack([o, c, -s], -1),
                     np.stack([o, s, c], -1)], axis=1)


@dataclass(frozen=True)
class SyntheticTrajectory:
    """The motion of :class:`MotionSpec`, starting (t = 0 s) at ``t0_ns``."""

    spec: MotionSpec = field(default_factory=MotionSpec)
    t0_ns: int = SYNTHETIC_EPOCH_NS

    def at(self, t_ns: np.ndarray) -> KinematicState:
        """The exact state at integer-nanosecond stamps."""
        t_ns = np.asarray(t_ns, dtype=np.int64).ravel()
        state = self.at_seconds((t_ns - self.t0_ns).astype(float) / NS_PER_S)
        return KinematicState(t_ns, state.p_W, state.v_W, state.a_W, state.R_WB, state.omega_B)

    def at_seconds(self, t_s: np.ndarray) -> KinematicState:
        """The exact state at times in seconds since the start (``t_ns`` is then derived)."""
        t = np.asarray(t_s, dtype=float).ravel()
        tau, dtau, ddtau = self.warp(t)
        spec = self.spec
        e, de, dde = _smoothstep((tau - spec.static_s) / spec.ramp_s)
        de, dde = de / spec.ramp_s, dde / spec.ramp_s**2

        def enveloped(terms: Terms) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            """e·f and its derivatives with respect to τ."""
            f, df, ddf = _sinusoids(terms, tau)
            return e * f, de * f + e * df, dde * f + 2.0 * de * df + e * ddf

        p = np.empty((len(t), 3))
        v = np.empty((len(t), 3))
        a = np.empty((len(t), 3))
        for axis, terms in enumerate((spec.x, spec.y, spec.z)):
            F, dF, ddF = enveloped(terms)
            p[:, axis] = spec.center[axis] + F
            v[:, axis] = dF * dtau                      # chain rule through τ(t)
            a[:, axis] = ddF * dtau**2 + dF * ddtau
        if any(spec.cruise):  # ∫e dτ: its derivatives are e and e' with respect to τ
            travel = spec.ramp_s * _smoothstep_integral((tau - spec.static_s) / spec.ramp_s)
            cruise = np.asarray(spec.cruise, dtype=float)
            p += np.outer(travel, cruise)
            v += np.outer(e * dtau, cruise)
            a += np.outer(de * dtau**2 + e * ddtau, cruise)

        yaw, dyaw, _ = enveloped(spec.yaw)
        pitch, dpitch, _ = enveloped(spec.pitch)
        roll, droll, _ = enveloped(spec.roll)
        yaw = yaw + spec.yaw0
        dyaw, dpitch, droll = dyaw * dtau, dpitch * dtau, droll * dtau
        E = _rot_z(yaw) @ _rot_y(pitch) @ _rot_x(roll)
        # Body rates of E = Rz(ψ) Ry(θ) Rx(φ) (ZYX Euler kinematics), then into the mounted
        # body: (E M)ᵀ d(E M)/dt = Mᵀ [ω_E]× M = [Mᵀ ω_E]×.
        sr, cr = np.sin(roll), np.cos(roll)
        sp, cp = np.sin(pitch), np.cos(pitch)
        omega_E = np.stack([droll - dyaw * sp,
                            dpitch * cr + dyaw * cp * sr,
                            -dpitch * sr + dyaw * cp * cr], axis=1)
        t_ns = self.t0_ns + np.round(t * NS_PER_S).astype(np.int64)
        return KinematicState(t_ns, p, v, a, E @ R_MOUNT, omega_E @ R_MOUNT)

    def warp(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """τ(t), τ'(t), τ''(t); the identity without a rest."""
        if self.spec.rest is None:
            return t, np.ones_like(t), np.zeros_like(t)
        start, duration = self.spec.rest
        T = self.spec.rest_transition_s
        # r(t) = S((t − (start − T))/T) − S((t − (start + duration))/T), S = smoothstep.
        x_in, x_out = (t - (start - T)) / T, (t - (start + duration)) / T
        r_in, dr_in, _ = _smoothstep(x_in)
        r_out, dr_out, _ = _smoothstep(x_out)
        integral = T * (_smoothstep_integral(x_in) - _smoothstep_integral(x_out))
        return t - integral, 1.0 - (r_in - r_out), -(dr_in - dr_out) / T
