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

Two things a fit must not turn into motion. Motion-capture positions jump now and then
(MH_03, MH_04 and MH_05 by 1-13 cm within one 5 ms sample: 63 m/s² once fitted), so a
step that departs from its neighbours' median velocity by more than
``MAX_STEP_DEVIATION_MPS`` is replaced by that median and the positions after it are
shifted with it (``stitched``). And a spline is poorly held at its ends, so the first and
last ``END_MARGIN_S`` are left out of the span it offers.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

if TYPE_CHECKING:
    from scipy.interpolate import BSpline

from ..io.groundtruth import Trajectory, quats_to_rotations
from .trajectory import NS_PER_S, KinematicState

KNOT_SPACING_S = 0.05  # 10 Hz of motion bandwidth: the fastest EuRoC turns, not its jitter
DEGREE = 5  # continuous jerk: the acceleration, and so the specific force, is smooth
# a flight changes its velocity by 2 m/s within a 5 ms sample only at 400 m/s²: a jump
MAX_STEP_DEVIATION_MPS = 2.0
MEDIAN_STEPS = 11  # the neighbours a step is compared with (55 ms at 200 Hz)
END_MARGIN_S = 0.5  # ten knot intervals at each end, where the fit is held by one side only


@dataclass(frozen=True)
class RecordedMotion:
    """Position and (unnormalized) quaternion splines over seconds since ``fit_t0_ns``; a
    :class:`~vio_backend.sim.trajectory.SyntheticTrajectory` stand-in for
    ``synthesize_imu`` (it has the same ``at``)."""

    position: BSpline  # (3,) per time: p_W
    quaternion: BSpline  # (4,) per time: x, y, z, w of R_WB, not of unit norm
    fit_t0_ns: int  # the spline's time origin: its first ground-truth pose
    t0_ns: int  # the span offered, END_MARGIN_S inside the fitted one
    t_end_ns: int
    stitched: int = 0  # position jumps taken out before the fit

    @classmethod
    def fit(cls, truth: Trajectory, knot_spacing_s: float = KNOT_SPACING_S) -> "RecordedMotion":
        """Fit the poses of ``truth`` (at least a few knot spacings long)."""
        # imported here: the command line builds the simulate parser for every command,
        # and scipy's interpolation took 0.4 s of each replay's start
        from scipy.interpolate import make_lsq_spline

        if knot_spacing_s <= 0:
            raise ValueError(f"knot spacing must be > 0 s, got {knot_spacing_s}")
        t_ns = np.asarray(truth.t_ns, dtype=np.int64)
        if len(t_ns) < 2 or np.any(np.diff(t_ns) <= 0):
            raise ValueError("ground-truth stamps must be strictly increasing, at least two")
        t = (t_ns - t_ns[0]).astype(float) / NS_PER_S
        intervals = int(np.floor(t[-1] / knot_spacing_s))
        shortest = max(DEGREE + 1, 2 * END_MARGIN_S / knot_spacing_s + 2) * knot_spacing_s
        if t[-1] < shortest:
            raise ValueError(f"ground truth spans {t[-1]:.2f} s; fitting its motion needs "
                             f"at least {shortest:.2f} s")
        interior = np.linspace(0.0, t[-1], intervals + 1)[1:-1]
        if len(t) < 2 * (intervals + DEGREE):
            raise ValueError(f"{len(t)} ground-truth poses over {t[-1]:.1f} s are too few "
                             f"for knots every {knot_spacing_s} s")
        knots = np.r_[np.zeros(DEGREE + 1), interior, np.full(DEGREE + 1, t[-1])]
        q = _continuous(np.asarray(truth.quats_xyzw, dtype=float))
        positions, stitched = _without_jumps(t, np.asarray(truth.positions, dtype=float))
        margin = round(END_MARGIN_S * NS_PER_S)
        return cls(make_lsq_spline(t, positions, knots, DEGREE),
                   make_lsq_spline(t, q, knots, DEGREE), int(t_ns[0]),
                   int(t_ns[0]) + margin, int(t_ns[-1]) - margin, stitched)

    def at(self, t_ns: np.ndarray) -> KinematicState:
        """The state at integer-nanosecond stamps inside the offered span."""
        t_ns, t = self._seconds(t_ns)
        s, ds = self.quaternion(t), self.quaternion(t, 1)
        norm = np.linalg.norm(s, axis=1, keepdims=True)
        q = s / norm
        dq = (ds - q * np.sum(q * ds, axis=1, keepdims=True)) / norm  # d(s/|s|)/dt
        return KinematicState(t_ns, self.position(t), self.position(t, 1), self.position(t, 2),
                              quats_to_rotations(q), body_rate(q, dq))

    def poses(self, t_ns: np.ndarray) -> Trajectory:
        """The fitted poses (unit quaternions) and velocities at ``t_ns``."""
        t_ns, t = self._seconds(t_ns)
        s = self.quaternion(t)
        return Trajectory(t_ns, self.position(t), s / np.linalg.norm(s, axis=1, keepdims=True),
                          self.position(t, 1))

    def _seconds(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The stamps (int64) and the spline's time [s] of each; stamps outside the offered
        span are refused."""
        t_ns = np.asarray(t_ns, dtype=np.int64).ravel()
        if len(t_ns) and (t_ns.min() < self.t0_ns or t_ns.max() > self.t_end_ns):
            raise ValueError("stamps outside the span of the fitted ground truth")
        return t_ns, (t_ns - self.fit_t0_ns).astype(float) / NS_PER_S


def body_rate(q_xyzw: np.ndarray, dq_xyzw: np.ndarray) -> np.ndarray:
    """ω_B from unit quaternions and their time derivatives: q̇ = ½ q ⊗ (0, ω_B), so
    ω_B = 2 vec(q* ⊗ q̇) = 2 (w v̇ − ẇ v − v × v̇) with q = (v, w)."""
    v, w = q_xyzw[:, :3], q_xyzw[:, 3:]
    dv, dw = dq_xyzw[:, :3], dq_xyzw[:, 3:]
    return 2.0 * (w * dv - dw * v - np.cross(v, dv))


def _without_jumps(t: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, int]:
    """``positions`` with each step that departs from the median velocity of its
    ``MEDIAN_STEPS`` neighbours by more than ``MAX_STEP_DEVIATION_MPS`` replaced by that
    median (every later position moves with it), and how many steps were."""
    dt = np.diff(t)[:, None]
    velocity = np.diff(positions, axis=0) / dt
    half = MEDIAN_STEPS // 2
    padded = np.pad(velocity, ((half, half), (0, 0)), mode="edge")
    median = np.median(sliding_window_view(padded, MEDIAN_STEPS, axis=0), axis=2)
    jumps = np.linalg.norm(velocity - median, axis=1) > MAX_STEP_DEVIATION_MPS
    if not jumps.any():
        return positions, 0
    steps = np.where(jumps[:, None], median, velocity) * dt
    return positions[0] + np.vstack([np.zeros((1, 3)), np.cumsum(steps, axis=0)]), int(jumps.sum())


def _continuous(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternions with signs flipped so that neighbours agree (q and −q are one
    rotation; a spline through a sign flip would pass through zero)."""
    q = q_xyzw / np.linalg.norm(q_xyzw, axis=1, keepdims=True)
    flips = np.concatenate([[False], np.sum(q[1:] * q[:-1], axis=1) < 0])
    return q * np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)[:, None]
