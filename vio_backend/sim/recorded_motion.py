"""A recorded flight's motion, smooth enough to differentiate: what an IMU would have
measured on a sequence that comes without one.

Eight of the eleven EuRoC sequences in shared/data have ground-truth poses but no IMU,
among them the fast ones (V1_03, V2_03, MH_04, MH_05). Differentiating their poses twice
would turn millimetre noise into tens of m/s² (1 mm at 200 Hz is 40 m/s²), so the
positions and the quaternion are fitted with least-squares quintic B-splines, knots every
``KNOT_SPACING_S``. The spline then *is* the motion: the synthesized IMU and the ground
truth written beside it both come from it, so they agree exactly, and the flight keeps the
recording's speeds, turns and pauses up to a few hertz (a MAV's flight; its vibration is
the IMU noise model's part).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline, make_lsq_spline

from ..io.groundtruth import Trajectory, quats_to_rotations
from .trajectory import NS_PER_S, KinematicState

KNOT_SPACING_S = 0.05  # 10 Hz of motion bandwidth: the fastest EuRoC turns, not its jitter
DEGREE = 5  # continuous jerk: the acceleration, and so the specific force, is smooth


@dataclass(frozen=True)
class RecordedMotion:
    """Position and (unnormalized) quaternion splines over seconds since ``t0_ns``; a
    :class:`~vio_backend.sim.trajectory.SyntheticTrajectory` stand-in for
    ``synthesize_imu`` (it has the same ``at``)."""

    position: BSpline  # (3,) per time: p_W
    quaternion: BSpline  # (4,) per time: x, y, z, w of R_WB, not of unit norm
    t0_ns: int
    t_end_ns: int

    @classmethod
    def fit(cls, truth: Trajectory, knot_spacing_s: float = KNOT_SPACING_S) -> "RecordedMotion":
        """Fit the poses of ``truth`` (at least a few knot spacings long)."""
        if knot_spacing_s <= 0:
            raise ValueError(f"knot spacing must be > 0 s, got {knot_spacing_s}")
        t_ns = np.asarray(truth.t_ns, dtype=np.int64)
        if len(t_ns) < 2 or np.any(np.diff(t_ns) <= 0):
            raise ValueError("ground-truth stamps must be strictly increasing, at least two")
        t = (t_ns - t_ns[0]).astype(float) / NS_PER_S
        intervals = int(np.floor(t[-1] / knot_spacing_s))
        if intervals < DEGREE + 1:
            raise ValueError(f"ground truth spans {t[-1]:.2f} s; fitting its motion needs "
                             f"at least {(DEGREE + 1) * knot_spacing_s:.2f} s")
        interior = np.linspace(0.0, t[-1], intervals + 1)[1:-1]
        if len(t) < 2 * (intervals + DEGREE):
            raise ValueError(f"{len(t)} ground-truth poses over {t[-1]:.1f} s are too few "
                             f"for knots every {knot_spacing_s} s")
        knots = np.r_[np.zeros(DEGREE + 1), interior, np.full(DEGREE + 1, t[-1])]
        q = _continuous(np.asarray(truth.quats_xyzw, dtype=float))
        return cls(make_lsq_spline(t, np.asarray(truth.positions, dtype=float), knots, DEGREE),
                   make_lsq_spline(t, q, knots, DEGREE), int(t_ns[0]), int(t_ns[-1]))

    def at(self, t_ns: np.ndarray) -> KinematicState:
        """The state at integer-nanosecond stamps inside the fitted span."""
        t_ns = np.asarray(t_ns, dtype=np.int64).ravel()
        if len(t_ns) and (t_ns.min() < self.t0_ns or t_ns.max() > self.t_end_ns):
            raise ValueError("stamps outside the span of the fitted ground truth")
        t = (t_ns - self.t0_ns).astype(float) / NS_PER_S
        s, ds = self.quaternion(t), self.quaternion(t, 1)
        norm = np.linalg.norm(s, axis=1, keepdims=True)
        q = s / norm
        dq = (ds - q * np.sum(q * ds, axis=1, keepdims=True)) / norm  # d(s/|s|)/dt
        return KinematicState(t_ns, self.position(t), self.position(t, 1), self.position(t, 2),
                              quats_to_rotations(q), body_rate(q, dq))

    def poses(self, t_ns: np.ndarray) -> Trajectory:
        """The fitted poses (unit quaternions) and velocities at ``t_ns``."""
        t = (np.asarray(t_ns, dtype=np.int64) - self.t0_ns).astype(float) / NS_PER_S
        s = self.quaternion(t)
        return Trajectory(t_ns, self.position(t), s / np.linalg.norm(s, axis=1, keepdims=True),
                          self.position(t, 1))


def body_rate(q_xyzw: np.ndarray, dq_xyzw: np.ndarray) -> np.ndarray:
    """ω_B from unit quaternions and their time derivatives: q̇ = ½ q ⊗ (0, ω_B), so
    ω_B = 2 vec(q* ⊗ q̇) = 2 (w v̇ − ẇ v − v × v̇) with q = (v, w)."""
    v, w = q_xyzw[:, :3], q_xyzw[:, 3:]
    dv, dw = dq_xyzw[:, :3], dq_xyzw[:, 3:]
    return 2.0 * (w * dv - dw * v - np.cross(v, dv))


def _continuous(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternions with signs flipped so that neighbours agree (q and −q are one
    rotation; a spline through a sign flip would pass through zero)."""
    q = q_xyzw / np.linalg.norm(q_xyzw, axis=1, keepdims=True)
    flips = np.concatenate([[False], np.sum(q[1:] * q[:-1], axis=1) < 0])
    return q * np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)[:, None]
