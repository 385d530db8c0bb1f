"""IMU synthesis from an exact trajectory, with the noise model the estimator assumes.

gyro = ω_B + b_g + n_g and acc = R_WBᵀ (a_W − g_W) + b_a + n_a with g_W = (0, 0, −g):
the discrete white noise has σ = density·√rate, and the biases walk with
σ = random_walk·√dt per step (Kalibr / EuRoC conventions, DESIGN §2). The noise is thus
exactly what the preintegration noise model describes, so an estimator's consistency can
be judged against it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator, Protocol

import numpy as np

from ..core.types import ImuSample
from .trajectory import NS_PER_S, KinematicState

DEFAULT_GYRO_BIAS = (0.01, -0.02, 0.015)
DEFAULT_ACC_BIAS = (0.05, -0.03, 0.04)


class Motion(Protocol):
    """What the IMU is synthesized from: a synthetic trajectory, or a recorded one fitted
    (``recorded_motion.RecordedMotion``)."""

    def at(self, t_ns: np.ndarray) -> KinematicState: ...


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time densities: white noise [unit/√Hz] and bias random walk [unit/s/√Hz]."""

    gyro_noise_density: float
    acc_noise_density: float
    gyro_random_walk: float
    acc_random_walk: float

    @classmethod
    def from_config(cls, cfg: Any) -> "ImuNoise":
        """The datasheet (uninflated) values of a Config: the truth, not the tuning."""
        return cls(cfg["imu.gyroscope_noise_density"], cfg["imu.accelerometer_noise_density"],
                   cfg["imu.gyroscope_random_walk"], cfg["imu.accelerometer_random_walk"])

    @classmethod
    def none(cls) -> "ImuNoise":
        return cls(0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ImuSeries:
    """Synthesized samples and the true biases at each sample."""

    t_ns: np.ndarray
    gyro: np.ndarray
    acc: np.ndarray
    bias_gyro: np.ndarray
    bias_acc: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    def samples(self) -> Iterator[ImuSample]:
        for t, acc, gyro in zip(self.t_ns, self.acc, self.gyro):
            yield ImuSample(int(t), acc=acc, gyro=gyro)


def _random_walk(start: np.ndarray, sigma_steps: np.ndarray,
                 rng: np.random.Generator) -> np.ndarray:
    """Bias at each sample: start, then cumulative Gaussian steps of the given σ."""
    steps = rng.standard_normal((len(sigma_steps), 3)) * sigma_steps[:, None]
    return start + np.vstack([np.zeros((1, 3)), np.cumsum(steps, axis=0)])


def synthesize_imu(trajectory: Motion, t_ns: np.ndarray, noise: ImuNoise,
                   rng: np.random.Generator, gyro_bias: np.ndarray = DEFAULT_GYRO_BIAS,
                   acc_bias: np.ndarray = DEFAULT_ACC_BIAS, gravity: float = 9.81) -> ImuSeries:
    """IMU samples at ``t_ns`` (sorted, at least two). Deterministic given ``rng``'s seed."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if len(t_ns) < 2 or np.any(np.diff(t_ns) <= 0):
        raise ValueError("IMU stamps must be strictly increasing, at least two")
    state = trajectory.at(t_ns)
    dt = np.diff(t_ns).astype(float) / NS_PER_S
    rate = 1.0 / float(np.median(dt))
    g_W = np.array([0.0, 0.0, -gravity])
    specific_force = np.einsum("nji,nj->ni", state.R_WB, state.a_W - g_W)  # R_WBᵀ (a − g)
    bias_g = _random_walk(np.asarray(gyro_bias, dtype=float),
                          noise.gyro_random_walk * np.sqrt(dt), rng)
    bias_a = _random_walk(np.asarray(acc_bias, dtype=float),
                          noise.acc_random_walk * np.sqrt(dt), rng)
    n = len(t_ns)
    gyro = (state.omega_B + bias_g
            + rng.standard_normal((n, 3)) * noise.gyro_noise_density * np.sqrt(rate))
    acc = (specific_force + bias_a
           + rng.standard_normal((n, 3)) * noise.acc_noise_density * np.sqrt(rate))
    return ImuSeries(t_ns, gyro, acc, bias_g, bias_a)
