"""Detecting that the rig is at rest, from IMU statistics that survive rotor vibration.

On a real MAV at rest the raw samples are far from quiet (EuRoC V1_01: accelerometer std up
to 1 m/s², gyro std up to 0.08 rad/s), so per-sample spread cannot tell rest from motion.
Means over half-windows can: vibration averages out, while motion shows as a change of
the mean specific force (the rig accelerates or tilts) or of the mean rate (it turns).
The specific-force norm must also match gravity, which rules out steady acceleration.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import Config
from .geometry import so3_exp


@dataclass(frozen=True)
class RestCheck:
    """The outcome of one window, with the reason when it is not at rest."""

    at_rest: bool
    reason: str
    mean_acc: np.ndarray
    mean_gyro: np.ndarray


class RestDetector:
    """Applies the ``init.*`` thresholds to a window of IMU samples."""

    def __init__(self, cfg: Config) -> None:
        self.window_ns = int(cfg["init.rest_window_s"] * 1e9)
        self.gravity = cfg["imu.gravity"]
        self.acc_norm_tol = cfg["init.acc_norm_tolerance"]
        self.acc_drift = cfg["init.acc_mean_drift"]
        self.gyro_drift = cfg["init.gyro_mean_drift"]
        self.gyro_max = cfg["init.gyro_mean_max"]

    def check(self, t_ns: np.ndarray, acc: np.ndarray, gyro: np.ndarray) -> RestCheck:
        """Is the rig at rest over these samples (expected to span ``window_ns``)?"""
        if len(t_ns) < 10 or t_ns[-1] - t_ns[0] < 0.9 * self.window_ns:
            return RestCheck(False, "not enough IMU data yet", np.zeros(3), np.zeros(3))
        mean_acc = acc.mean(axis=0)
        mean_gyro = gyro.mean(axis=0)
        half = len(t_ns) // 2
        acc_change = np.linalg.norm(acc[:half].mean(axis=0) - acc[half:].mean(axis=0))
        gyro_change = np.linalg.norm(gyro[:half].mean(axis=0) - gyro[half:].mean(axis=0))
        norm_error = abs(np.linalg.norm(mean_acc) - self.gravity)
        if norm_error > self.acc_norm_tol:
            reason = f"specific force {np.linalg.norm(mean_acc):.2f} m/s^2 is not gravity"
        elif acc_change > self.acc_drift:
            reason = f"mean specific force changes by {acc_change:.2f} m/s^2"
        elif gyro_change > self.gyro_drift:
            reason = f"mean rotation rate changes by {gyro_change:.3f} rad/s"
        elif np.linalg.norm(mean_gyro) > self.gyro_max:
            reason = f"rotating at {np.linalg.norm(mean_gyro):.2f} rad/s"
        else:
            return RestCheck(True, "at rest", mean_acc, mean_gyro)
        return RestCheck(False, reason, mean_acc, mean_gyro)


def gravity_aligned_rotation(mean_acc: np.ndarray) -> np.ndarray:
    """R_WB that maps the measured specific force direction onto world +z.

    At rest the accelerometer reads -g expressed in the body, i.e. "up". The rotation is
    the shortest arc from that direction to +z; its heading is the gauge choice "yaw 0"
    (yaw is unobservable, and Euler yaw is undefined for an IMU mounted x-up as on EuRoC).
    """
    a = np.asarray(mean_acc, dtype=float)
    a = a / np.linalg.norm(a)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(a, z)
    s = np.linalg.norm(axis)
    c = float(np.dot(a, z))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return so3_exp(axis / s * np.arctan2(s, c))
