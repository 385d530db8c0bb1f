"""IMU preintegration parameters and integration between two keyframes.

GTSAM's ``PreintegrationCombinedParams`` defaults to identity covariances, which make the
factor meaningless, so every covariance is set here from the configured noise densities
(continuous time; GTSAM scales by dt itself). Initial bias uncertainty is not part of the
factor (GTSAM 4.3); it is a prior on the first bias, added by the estimator.
"""
from __future__ import annotations

import gtsam
import numpy as np

from .config import Config


def make_params(cfg: Config) -> gtsam.PreintegrationCombinedParams:
    """Combined-IMU parameters: z-up world, gravity −z, covariances from the densities."""
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(cfg["imu.gravity"])
    white = cfg["imu.noise_inflation"]
    walk = cfg["imu.random_walk_inflation"]
    eye = np.eye(3)
    p.setGyroscopeCovariance((white * cfg["imu.gyroscope_noise_density"]) ** 2 * eye)
    p.setAccelerometerCovariance((white * cfg["imu.accelerometer_noise_density"]) ** 2 * eye)
    p.setIntegrationCovariance(cfg["imu.integration_sigma"] ** 2 * eye)
    p.setBiasOmegaCovariance((walk * cfg["imu.gyroscope_random_walk"]) ** 2 * eye)
    p.setBiasAccCovariance((walk * cfg["imu.accelerometer_random_walk"]) ** 2 * eye)
    return p


def bridge_params(cfg: Config, interval_s: float,
                  gap_s: float) -> gtsam.PreintegrationCombinedParams:
    """Parameters for a keyframe interval of ``interval_s`` that holds an IMU gap of
    ``gap_s``: the motion inside the gap is unknown, up to ``imu.gap_acc_sigma`` of
    acceleration and ``imu.gap_gyro_sigma`` of rotation rate.

    One set of parameters serves the whole interval, so the extra white noise is spread
    over it: a density d over T adds d²·T to the velocity variance, and d² =
    σ²·gap²/T makes that (σ·gap)², the gap's own share. The samples on both sides of the
    gap are measured and keep their own noise.
    """
    p = make_params(cfg)
    spread = gap_s**2 / max(interval_s, gap_s)
    eye = np.eye(3)
    p.setAccelerometerCovariance(p.getAccelerometerCovariance()
                                 + cfg["imu.gap_acc_sigma"] ** 2 * spread * eye)
    p.setGyroscopeCovariance(p.getGyroscopeCovariance()
                             + cfg["imu.gap_gyro_sigma"] ** 2 * spread * eye)
    return p


def integrate(pim: gtsam.PreintegratedCombinedMeasurements, t_ns: np.ndarray,
              acc: np.ndarray, gyro: np.ndarray) -> None:
    """Add the samples of one window (as returned by ``ImuBuffer.window``) to ``pim``.

    Each interval between consecutive stamps is integrated once with the mean of its two
    end samples (second-order accurate, where holding the first sample is first-order).
    Intervals of zero length cannot occur: the buffer refuses repeated stamps.
    """
    dts = np.diff(t_ns) * 1e-9
    acc_mid = 0.5 * (acc[1:] + acc[:-1])
    gyro_mid = 0.5 * (gyro[1:] + gyro[:-1])
    # GTSAM applies each interval's acceleration in the body frame at the interval's
    # start; the mean specific force is measured half a rotation step later. Rotating it
    # back by Exp(ω·dt/2) (to first order: a + (ω×a)·dt/2) removes the first-order error.
    bias = pim.biasHat()
    acc_mid = acc_mid + 0.5 * dts[:, None] * np.cross(gyro_mid - bias.gyroscope(),
                                                      acc_mid - bias.accelerometer())
    for dt, a, w in zip(dts, acc_mid, gyro_mid):
        pim.integrateMeasurement(a, w, float(dt))  # accelerometer first in the 4.3 wheel


def preintegrate(params: gtsam.PreintegrationCombinedParams, bias: gtsam.imuBias.ConstantBias,
                 t_ns: np.ndarray, acc: np.ndarray,
                 gyro: np.ndarray) -> gtsam.PreintegratedCombinedMeasurements:
    """A fresh preintegration of one window, linearized at ``bias``."""
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
    integrate(pim, t_ns, acc, gyro)
    return pim
