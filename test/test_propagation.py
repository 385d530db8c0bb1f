"""IMU-rate propagation: the analytic Jacobian against numerical differentiation, and the
propagated covariance against a Monte Carlo of the same prediction."""
import gtsam
import numpy as np

from vio_backend.core.config import Config
from vio_backend.core.geometry import so3_exp
from vio_backend.core.imu_buffer import ImuBuffer
from vio_backend.core.preintegration import make_params
from vio_backend.core.propagation import ImuPropagator, prediction_jacobian
from vio_backend.core.types import ImuSample, NavEstimate

PARAMS = make_params(Config())


def _pim(rng, n=60, dt=0.005):
    bias = gtsam.imuBias.ConstantBias(np.array([0.02, -0.01, 0.03]), np.array([0.01, 0.0, -0.02]))
    pim = gtsam.PreintegratedCombinedMeasurements(PARAMS, bias)
    for k in range(n):
        acc = np.array([9.5, 0.3 * np.sin(k * 0.1), -0.5]) + rng.normal(0, 0.1, 3)
        gyro = np.array([0.3, -0.2 * np.cos(k * 0.05), 0.5])
        pim.integrateMeasurement(acc, gyro, dt)
    return pim, bias


def _state(R, p, v, xi):
    """Apply a 9-vector perturbation [δθ, δρ, δv] in the propagator's convention."""
    R2 = R @ so3_exp(xi[:3])
    return gtsam.NavState(gtsam.Pose3(gtsam.Rot3(R2), p + R @ xi[3:6]), v + xi[6:9])


def _error(nav_j, ref_j):
    R, Rr = nav_j.pose().rotation().matrix(), ref_j.pose().rotation().matrix()
    dtheta = gtsam.Rot3.Logmap(gtsam.Rot3(Rr.T @ R))
    drho = Rr.T @ (nav_j.pose().translation() - ref_j.pose().translation())
    dv = nav_j.velocity() - ref_j.velocity()
    return np.r_[dtheta, drho, dv]


def test_prediction_jacobian_matches_numerical_differentiation():
    rng = np.random.default_rng(1)
    pim, bias = _pim(rng)
    R = so3_exp(np.array([0.4, -0.3, 1.1]))
    p, v = np.array([1.0, -2.0, 0.5]), np.array([0.7, 0.2, -0.4])
    ref = pim.predict(_state(R, p, v, np.zeros(9)), bias)
    F = prediction_jacobian(R, pim.deltaRij().matrix(), np.asarray(pim.deltaPij()),
                            np.asarray(pim.deltaVij()), pim.deltaTij())
    eps = 1e-6
    numeric = np.zeros((9, 9))
    for k in range(9):
        xi = np.zeros(9)
        xi[k] = eps
        plus = _error(pim.predict(_state(R, p, v, xi), bias), ref)
        minus = _error(pim.predict(_state(R, p, v, -xi), bias), ref)
        numeric[:, k] = (plus - minus) / (2 * eps)
    assert np.allclose(F, numeric, atol=1e-6)


def test_propagated_covariance_matches_monte_carlo_of_the_initial_state():
    """With the IMU noise set to (nearly) zero, the propagated covariance is F Σ Fᵀ; compare
    it with samples pushed through GTSAM's own prediction."""
    rng = np.random.default_rng(2)
    buffer = ImuBuffer()
    for k in range(41):
        t = k * 5_000_000
        buffer.add(ImuSample(t, np.array([9.7, 0.5, -0.2]), np.array([0.2, 0.4, -0.3])))
    R = so3_exp(np.array([0.2, 0.1, -0.5]))
    sigmas = np.array([0.01, 0.02, 0.005, 0.05, 0.02, 0.03, 0.1, 0.05, 0.02])
    joint = np.diag(sigmas**2)
    origin = NavEstimate(0, R, np.zeros(3), np.array([1.0, 0.0, 0.0]), np.zeros(3), np.zeros(3),
                         joint[:6, :6], joint[6:, 6:])
    quiet = make_params(Config({"imu.noise_inflation": 1.0, "imu.integration_sigma": 0.0,
                                "imu.gyroscope_noise_density": 1e-12,
                                "imu.accelerometer_noise_density": 1e-12}))
    prop = ImuPropagator(quiet)
    prop.reset(origin, joint)
    out = prop.predict(buffer)
    assert out is not None and out.t_ns == 200_000_000
    bias = gtsam.imuBias.ConstantBias()
    pim = gtsam.PreintegratedCombinedMeasurements(quiet, bias)
    t, acc, gyro = buffer.window(0, 200_000_000)
    from vio_backend.core.preintegration import integrate
    integrate(pim, t, acc, gyro)
    ref = pim.predict(_state(R, np.zeros(3), origin.v_W, np.zeros(9)), bias)
    samples = np.array([_error(pim.predict(_state(R, np.zeros(3), origin.v_W, sigmas * rng.normal(size=9)), bias), ref)
                        for _ in range(4000)])
    sample_cov = np.cov(samples.T)
    cov = np.block([[out.pose_cov, np.zeros((6, 3))], [np.zeros((3, 6)), out.vel_cov]])
    assert np.allclose(np.sqrt(np.diag(sample_cov)), np.sqrt(np.diag(cov)), rtol=0.06)
    assert np.allclose(out.p_WB, ref.pose().translation(), atol=1e-9)
