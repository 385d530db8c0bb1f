"""IMU-rate propagation of the newest keyframe estimate, with its covariance.

Between keyframes the node publishes the keyframe state carried forward by the IMU. The
mean comes from GTSAM's preintegration; the covariance is propagated to first order:

    Σ_j = F Σ_i Fᵀ + M Q Mᵀ

with the state ordered [δθ, δρ] (pose, right perturbation, body axes) then δv (world),
F the Jacobian of the prediction with respect to the keyframe state (derived below and
checked against numerical differentiation in ``test_propagation``), Q the preintegrated
measurement covariance and M its map into the same tangent spaces. The propagation is
lazy: nothing is integrated until a host asks, so the offline replay pays nothing.
"""
from __future__ import annotations

import gtsam
import numpy as np

from .geometry import skew
from .imu_buffer import ImuBuffer
from .preintegration import integrate
from .types import NavEstimate


def prediction_jacobian(R_i: np.ndarray, delta_R: np.ndarray, delta_p: np.ndarray,
                        delta_v: np.ndarray, dt: float) -> np.ndarray:
    """d(state_j)/d(state_i) for state = [δθ, δρ (body), δv (world)] (9x9).

    With R_i' = R_i Exp(δθ), p_i' = p_i + R_i δρ, v_i' = v_i + δv:
      R_j = R_i ΔR                         -> δθ_j = ΔRᵀ δθ
      p_j = p_i + v_i Δt + ½gΔt² + R_i Δp  -> δρ_j = ΔRᵀ δρ + R_jᵀ Δt δv − ΔRᵀ [Δp]× δθ
      v_j = v_i + gΔt + R_i Δv             -> δv_j = δv − R_i [Δv]× δθ
    """
    R_j = R_i @ delta_R
    F = np.zeros((9, 9))
    F[0:3, 0:3] = delta_R.T
    F[3:6, 0:3] = -delta_R.T @ skew(delta_p)
    F[3:6, 3:6] = delta_R.T
    F[3:6, 6:9] = R_j.T * dt
    F[6:9, 0:3] = -R_i @ skew(delta_v)
    F[6:9, 6:9] = np.eye(3)
    return F


def noise_map(R_i: np.ndarray, delta_R: np.ndarray) -> np.ndarray:
    """Maps preintegration noise [δΔθ (frame j), δΔp, δΔv (frame i)] into the state."""
    M = np.zeros((9, 9))
    M[0:3, 0:3] = np.eye(3)
    M[3:6, 3:6] = delta_R.T  # R_jᵀ R_i
    M[6:9, 6:9] = R_i
    return M


class ImuPropagator:
    """Carries one keyframe state forward through the samples in an ``ImuBuffer``."""

    def __init__(self, params: gtsam.PreintegrationCombinedParams) -> None:
        self._params = params
        self._origin: NavEstimate | None = None
        self._pim: gtsam.PreintegratedCombinedMeasurements | None = None
        self._bias: gtsam.imuBias.ConstantBias | None = None
        self._t_ns = 0

    def reset(self, origin: NavEstimate, joint_cov: np.ndarray) -> None:
        """Start from a keyframe estimate and its 9x9 joint pose-velocity covariance."""
        self._origin = origin
        self._joint = np.asarray(joint_cov, dtype=float)
        self._bias = gtsam.imuBias.ConstantBias(origin.bias_acc, origin.bias_gyro)
        self._pim = gtsam.PreintegratedCombinedMeasurements(self._params, self._bias)
        self._t_ns = origin.t_ns
        self._last_sample: tuple[int, np.ndarray, np.ndarray] | None = None

    def predict(self, buffer: ImuBuffer) -> NavEstimate | None:
        """The state at the newest buffered sample, or None before the first keyframe."""
        if self._origin is None or not buffer.covers(self._t_ns + 1):
            return None
        end = buffer.last_t_ns
        t, acc, gyro = buffer.window(self._t_ns, end)
        integrate(self._pim, t, acc, gyro)
        self._t_ns = end
        return self._estimate(end, gyro[-1])

    def _estimate(self, t_ns: int, gyro: np.ndarray) -> NavEstimate:
        origin = self._origin
        pose_i = gtsam.Pose3(gtsam.Rot3(origin.R_WB), origin.p_WB)
        nav = self._pim.predict(gtsam.NavState(pose_i, origin.v_W), self._bias)
        delta_R = self._pim.deltaRij().matrix()
        F = prediction_jacobian(origin.R_WB, delta_R, np.asarray(self._pim.deltaPij()),
                                np.asarray(self._pim.deltaVij()), self._pim.deltaTij())
        M = noise_map(origin.R_WB, delta_R)
        Q = np.asarray(self._pim.preintMeasCov())[:9, :9]
        cov = F @ self._joint @ F.T + M @ Q @ M.T
        return NavEstimate(
            t_ns=t_ns, R_WB=nav.pose().rotation().matrix(),
            p_WB=np.asarray(nav.pose().translation()), v_W=np.asarray(nav.velocity()),
            bias_acc=origin.bias_acc, bias_gyro=origin.bias_gyro,
            pose_cov=cov[:6, :6], vel_cov=cov[6:, 6:], omega_B=gyro - origin.bias_gyro,
            keyframe_index=origin.keyframe_index)
