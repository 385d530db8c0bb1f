"""Preintegration against the exact synthetic trajectory, and the parameter wiring."""
import gtsam
import numpy as np
import pytest

from vio_backend.core.config import Config
from vio_backend.core.imu_buffer import ImuBuffer
from vio_backend.core.preintegration import bridge_params, make_params, preintegrate
from vio_backend.core.types import ImuSample
from vio_backend.sim.imu import ImuNoise, synthesize_imu
from vio_backend.sim.trajectory import MotionSpec, SyntheticTrajectory, regular_stamps

CFG = Config()


def test_every_covariance_is_set_from_the_densities():
    p = make_params(CFG)
    white, walk = CFG["imu.noise_inflation"], CFG["imu.random_walk_inflation"]
    assert np.allclose(p.getGyroscopeCovariance(),
                       (white * CFG["imu.gyroscope_noise_density"]) ** 2 * np.eye(3))
    assert np.allclose(p.getAccelerometerCovariance(),
                       (white * CFG["imu.accelerometer_noise_density"]) ** 2 * np.eye(3))
    assert np.allclose(p.getBiasOmegaCovariance(),
                       (walk * CFG["imu.gyroscope_random_walk"]) ** 2 * np.eye(3))
    assert np.allclose(p.getBiasAccCovariance(),
                       (walk * CFG["imu.accelerometer_random_walk"]) ** 2 * np.eye(3))
    assert np.allclose(p.getIntegrationCovariance(), CFG["imu.integration_sigma"] ** 2 * np.eye(3))
    assert np.allclose(p.n_gravity, [0.0, 0.0, -CFG["imu.gravity"]])


@pytest.mark.parametrize("t_start", [8.0, 15.3, 27.9])
def test_noise_free_preintegration_over_one_second_is_within_a_millimetre(t_start):
    traj = SyntheticTrajectory(MotionSpec())
    t0 = traj.t0_ns
    stamps = regular_stamps(t0, t0 + 40 * 10**9, 200.0)
    imu = synthesize_imu(traj, stamps, ImuNoise.none(), np.random.default_rng(0),
                         (0.01, -0.02, 0.015), (0.05, -0.03, 0.04), 9.81)
    buf = ImuBuffer()
    for t, a, w in zip(imu.t_ns, imu.acc, imu.gyro):
        buf.add(ImuSample(int(t), a, w))
    # keyframe stamps between IMU samples, as image stamps are
    ta = t0 + int(t_start * 1e9) + 1_234_567
    tb = ta + 10**9
    t, acc, gyro = buf.window(ta, tb)
    bias = gtsam.imuBias.ConstantBias(np.array([0.05, -0.03, 0.04]), np.array([0.01, -0.02, 0.015]))
    pim = preintegrate(make_params(CFG), bias, t, acc, gyro)
    truth = traj.at(np.array([ta, tb]))
    start = gtsam.NavState(gtsam.Pose3(gtsam.Rot3(truth.R_WB[0]), truth.p_W[0]), truth.v_W[0])
    predicted = pim.predict(start, bias)
    err = np.linalg.norm(predicted.pose().translation() - truth.p_W[1])
    print(f"position error after 1 s: {err * 1e3:.3f} mm")
    assert err < 1e-3
    assert np.linalg.norm(predicted.velocity() - truth.v_W[1]) < 2e-3
    dR = gtsam.Rot3.Logmap(gtsam.Rot3(truth.R_WB[1].T @ predicted.pose().rotation().matrix()))
    assert np.linalg.norm(dR) < 1e-4
    assert pim.deltaTij() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("gap_s", [0.2, 0.8])
def test_a_bridged_gap_adds_its_unknown_motion_to_the_factor_covariance(gap_s):
    """Across an IMU gap of T s the factor's velocity variance grows by (σ_a·T)² and its
    rotation variance by (σ_ω·T)², whatever the length of the keyframe interval around
    the gap (the extra noise is spread over the interval)."""
    traj = SyntheticTrajectory(MotionSpec())
    t0 = traj.t0_ns + 10 * 10**9
    stamps = regular_stamps(t0, t0 + 2 * 10**9, 200.0)
    imu = synthesize_imu(traj, stamps, ImuNoise.none(), np.random.default_rng(0),
                         (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 9.81)
    gap_start = stamps[40]
    keep = (stamps <= gap_start) | (stamps >= gap_start + int(gap_s * 1e9))
    t, acc, gyro = imu.t_ns[keep], imu.acc[keep], imu.gyro[keep]
    measured_gap = float(np.diff(t).max()) * 1e-9
    interval = (t[-1] - t[0]) * 1e-9
    bias = gtsam.imuBias.ConstantBias()
    plain = preintegrate(make_params(CFG), bias, t, acc, gyro).preintMeasCov()
    for acc_sigma, gyro_sigma, block, sigma in ((2.0, 0.0, slice(6, 9), 2.0),
                                                (0.0, 0.5, slice(0, 3), 0.5)):
        cfg = CFG.with_values({"imu.gap_acc_sigma": acc_sigma, "imu.gap_gyro_sigma": gyro_sigma})
        params = bridge_params(cfg, interval, measured_gap)
        bridged = preintegrate(params, bias, t, acc, gyro).preintMeasCov()
        added = np.diag(bridged - plain)[block]
        print(f"gap {measured_gap:.3f} s in {interval:.3f} s: added σ {np.sqrt(added)}")
        # rotation: within 10 %, the right Jacobian of the rotation during the interval
        assert np.allclose(np.sqrt(added), sigma * measured_gap, rtol=0.1)
