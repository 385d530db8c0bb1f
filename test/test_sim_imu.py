"""IMU synthesis: exact at rest, integrates back to the trajectory, noise as specified."""
from __future__ import annotations

import numpy as np

from vio_backend.core.config import Config
from vio_backend.core.geometry import so3_exp, so3_log
from vio_backend.sim.imu import ImuNoise, synthesize_imu
from vio_backend.sim.trajectory import SyntheticTrajectory, regular_stamps

G = 9.81


def stamps(trajectory: SyntheticTrajectory, seconds: float, rate: float = 200.0) -> np.ndarray:
    return regular_stamps(trajectory.t0_ns, trajectory.t0_ns + round(seconds * 1e9), rate)


def test_static_reading_is_gravity_on_x_plus_bias() -> None:
    trajectory = SyntheticTrajectory()
    bg, ba = np.array([0.01, -0.02, 0.015]), np.array([0.05, -0.03, 0.04])
    imu = synthesize_imu(trajectory, stamps(trajectory, 2.0), ImuNoise.none(),
                         np.random.default_rng(0), bg, ba)
    np.testing.assert_allclose(imu.acc, np.tile([G, 0, 0] + ba, (len(imu), 1)), atol=1e-12)
    np.testing.assert_allclose(imu.gyro, np.tile(bg, (len(imu), 1)), atol=1e-15)


def test_integrating_noise_free_imu_reproduces_the_trajectory() -> None:
    trajectory = SyntheticTrajectory()
    t = stamps(trajectory, 20.0)  # 3 s rest, 4 s ramp, then full motion
    imu = synthesize_imu(trajectory, t, ImuNoise.none(), np.random.default_rng(0),
                         np.zeros(3), np.zeros(3), gravity=G)
    start = trajectory.at(t[:1])
    R, p, v = start.R_WB[0], start.p_W[0], start.v_W[0]
    g = np.array([0.0, 0.0, -G])
    dt = 1.0 / 200.0
    for k in range(len(t) - 1):  # trapezoidal rule on the 200 Hz samples
        R_next = R @ so3_exp(0.5 * (imu.gyro[k] + imu.gyro[k + 1]) * dt)
        a0, a1 = R @ imu.acc[k] + g, R_next @ imu.acc[k + 1] + g
        p = p + v * dt + dt * dt * (a0 / 3.0 + a1 / 6.0)
        v = v + 0.5 * (a0 + a1) * dt
        R = R_next
    end = trajectory.at(t[-1:])
    assert np.linalg.norm(p - end.p_W[0]) < 1e-3
    assert np.linalg.norm(v - end.v_W[0]) < 1e-4
    assert np.linalg.norm(so3_log(end.R_WB[0].T @ R)) < 1e-5


def test_noise_and_random_walk_statistics() -> None:
    cfg = Config()
    noise = ImuNoise.from_config(cfg)
    assert noise.gyro_noise_density == cfg["imu.gyroscope_noise_density"]
    trajectory = SyntheticTrajectory()
    t = stamps(trajectory, 300.0)
    imu = synthesize_imu(trajectory, t, noise, np.random.default_rng(42))
    truth = trajectory.at(t)
    gyro_noise = imu.gyro - truth.omega_B - imu.bias_gyro
    expected = noise.gyro_noise_density * np.sqrt(200.0)
    np.testing.assert_allclose(gyro_noise.std(axis=0), expected, rtol=0.03)
    specific = np.einsum("nji,nj->ni", truth.R_WB, truth.a_W + [0, 0, G])
    acc_noise = imu.acc - specific - imu.bias_acc
    np.testing.assert_allclose(acc_noise.std(axis=0), noise.acc_noise_density * np.sqrt(200.0),
                               rtol=0.03)
    steps = np.diff(imu.bias_acc, axis=0)
    np.testing.assert_allclose(steps.std(axis=0), noise.acc_random_walk * np.sqrt(0.005),
                               rtol=0.03)
    np.testing.assert_allclose(imu.bias_gyro[0], [0.01, -0.02, 0.015])


def test_deterministic_given_the_seed() -> None:
    trajectory = SyntheticTrajectory()
    t = stamps(trajectory, 1.0)
    noise = ImuNoise.from_config(Config())
    a = synthesize_imu(trajectory, t, noise, np.random.default_rng(7))
    b = synthesize_imu(trajectory, t, noise, np.random.default_rng(7))
    c = synthesize_imu(trajectory, t, noise, np.random.default_rng(8))
    np.testing.assert_array_equal(a.acc, b.acc)
    assert not np.array_equal(a.acc, c.acc)
    assert [s.t_ns for s in a.samples()] == t.tolist()
