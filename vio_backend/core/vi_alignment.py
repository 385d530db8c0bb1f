"""Visual-inertial alignment: metric scale, gravity, velocities and gyro bias from an
up-to-scale camera trajectory and the IMU (VINS-Mono, Qin, Li, Shen, T-RO 2018, §V-B).

The second half of a moving start, after ``sfm.py``. Frames are the window's images;
the SfM frame ``l`` is the reference camera's. Body poses follow from the camera poses
through the extrinsic: R_lb = R_lc·R_BCᵀ, and p_lb = s·p̄_lc − R_lb·p_BC with the unknown
metric scale s and the up-to-scale camera centres p̄.

1. Gyro bias: the rotations between consecutive frames from SfM against the preintegrated
   ones, linearized in the bias (Jacobians by finite differences of GTSAM's first-order
   bias correction), Gauss-Newton in a few linear least-squares steps.
2. With the IMU re-preintegrated at that bias, one linear least-squares problem in every
   frame's velocity, the gravity vector and the scale, from the preintegrated Δp and Δv
   between consecutive frames (GTSAM convention, gravity vector g in frame l):
       R_iᵀ (p_j − p_i − v_i·Δt − ½ g Δt²) = Δp_ij,   R_iᵀ (v_j − v_i − g Δt) = Δv_ij.
3. Gravity refined on its sphere at the known magnitude: g = |g|·ĝ₀ + B w with a 2-D
   tangent basis B, a few iterations, velocities and scale solved with it.

The accelerometer bias is left at zero here, as in VINS-Mono: the batch refinement that
follows estimates it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from .geometry import so3_log
from .preintegration import preintegrate

# Gauss-Newton steps for the gyro bias and iterations of the gravity refinement.
GYRO_BIAS_STEPS = 2
GRAVITY_ITERATIONS = 4
FINITE_DIFFERENCE = 1e-4  # [rad/s]

ImuWindow = tuple[np.ndarray, np.ndarray, np.ndarray]  # (t_ns, acc, gyro), ImuBuffer.window


@dataclass(frozen=True)
class Alignment:
    """The outcome: metric scale, gravity and velocities in frame ``l``, the gyro bias,
    the preintegrations at that bias, and the figures a refusal is judged on."""

    scale: float
    gravity_l: np.ndarray
    velocities_l: np.ndarray  # (n, 3)
    gyro_bias: np.ndarray
    pims: list = field(repr=False)
    gravity_norm_error: float  # relative error of |g| from the free linear solve
    residual: float  # RMS of the refined linear system [m and m/s]
    scale_std: float  # relative standard deviation of the scale from that system's fit
    rotation_residual_deg: float  # RMS SfM-vs-gyro rotation disagreement after the bias


def body_rotations(R_lc: np.ndarray, T_BC: np.ndarray) -> np.ndarray:
    """R_lb of every frame from the camera rotations: R_lc·R_BCᵀ."""
    return np.asarray(R_lc) @ T_BC[:3, :3].T


def _delta_rotation(pim: gtsam.PreintegratedCombinedMeasurements,
                    gyro_bias: np.ndarray) -> np.ndarray:
    """The preintegrated rotation, corrected to first order for ``gyro_bias``."""
    bias = gtsam.imuBias.ConstantBias(np.asarray(pim.biasHat().accelerometer()), gyro_bias)
    return pim.predict(gtsam.NavState(), bias).attitude().matrix()


def solve_gyro_bias(R_lb: np.ndarray, windows: list[ImuWindow],
                    params: gtsam.PreintegrationCombinedParams,
                    bias0: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Gyro bias making the preintegrated rotations match the SfM ones, and the RMS of
    the remaining disagreement [deg]."""
    bias = np.zeros(3) if bias0 is None else np.asarray(bias0, dtype=float)
    for _ in range(GYRO_BIAS_STEPS):
        H = np.zeros((3, 3))
        b = np.zeros(3)
        for i, window in enumerate(windows):
            pim = preintegrate(params, gtsam.imuBias.ConstantBias(np.zeros(3), bias), *window)
            R_vis = R_lb[i].T @ R_lb[i + 1]
            dR = _delta_rotation(pim, bias)
            r = so3_log(dR.T @ R_vis)
            J = np.empty((3, 3))
            for m in range(3):
                step = bias.copy()
                step[m] += FINITE_DIFFERENCE
                J[:, m] = so3_log(dR.T @ _delta_rotation(pim, step)) / FINITE_DIFFERENCE
            H += J.T @ J
            b += J.T @ r
        bias = bias + np.linalg.solve(H, b)
    errors = []
    for i, window in enumerate(windows):
        pim = preintegrate(params, gtsam.imuBias.ConstantBias(np.zeros(3), bias), *window)
        errors.append(so3_log(pim.deltaRij().matrix().T @ (R_lb[i].T @ R_lb[i + 1])))
    return bias, float(np.degrees(np.sqrt(np.mean(np.sum(np.square(errors), axis=1)))))


def _rows(R_lb: np.ndarray, p_lc: np.ndarray, pims: list, p_BC: np.ndarray,
          gravity_columns: int) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """The linear system A x = y of step 2 with x = [v_0..v_{n-1}, gravity part, s]; the
    gravity part's coefficient blocks (−½R_iᵀΔt², −R_iᵀΔt) are returned per pair so the
    refinement can map them through its tangent basis."""
    n = len(R_lb)
    cols = 3 * n + gravity_columns + 1
    A = np.zeros((6 * (n - 1), cols))
    y = np.zeros(6 * (n - 1))
    g_blocks = []
    for i, pim in enumerate(pims):
        j = i + 1
        dt = pim.deltaTij()
        Ri = R_lb[i].T
        r = slice(6 * i, 6 * i + 3)
        A[r, 3 * i:3 * i + 3] = -Ri * dt
        A[r, -1] = Ri @ (p_lc[j] - p_lc[i])
        y[r] = np.asarray(pim.deltaPij()) + Ri @ R_lb[j] @ p_BC - p_BC
        r = slice(6 * i + 3, 6 * i + 6)
        A[r, 3 * i:3 * i + 3] = -Ri
        A[r, 3 * j:3 * j + 3] = Ri
        y[r] = np.asarray(pim.deltaVij())
        g_blocks.append(np.vstack([-0.5 * Ri * dt * dt, -Ri * dt]))
    return A, y, g_blocks


def linear_alignment(R_lb: np.ndarray, p_lc: np.ndarray, pims: list,
                     p_BC: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Velocities (n, 3), gravity and scale from the free linear problem (step 2)."""
    n = len(R_lb)
    A, y, g_blocks = _rows(R_lb, p_lc, pims, p_BC, 3)
    for i, block in enumerate(g_blocks):
        A[6 * i:6 * i + 6, 3 * n:3 * n + 3] = block
    x = np.linalg.lstsq(A, y, rcond=None)[0]
    return x[:3 * n].reshape(n, 3), x[3 * n:3 * n + 3], float(x[-1])


def tangent_basis(g: np.ndarray) -> np.ndarray:
    """3x2 orthonormal basis of the plane normal to ``g``."""
    a = g / np.linalg.norm(g)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    b1 = np.cross(a, helper)
    b1 /= np.linalg.norm(b1)
    return np.c_[b1, np.cross(a, b1)]


def refine_gravity(R_lb: np.ndarray, p_lc: np.ndarray, pims: list, p_BC: np.ndarray,
                   g0: np.ndarray, magnitude: float, scale: float | None = None
                   ) -> tuple[np.ndarray, np.ndarray, float, float, float]:
    """Step 3: gravity of known magnitude near ``g0``; returns velocities, gravity, scale,
    the RMS residual of the last solve and the scale's relative standard deviation
    (residual variance times (AᵀA)⁻¹: a window without acceleration leaves the scale
    free, and a fit can then land on any value, even near zero). A known ``scale`` (from
    stereo depth) is held: only velocities and gravity are solved, and its deviation is
    returned as 0 (the caller knows its own)."""
    n = len(R_lb)
    known = scale
    g = magnitude * g0 / np.linalg.norm(g0)
    residual = np.inf
    for _ in range(GRAVITY_ITERATIONS):
        basis = tangent_basis(g)
        A, y, g_blocks = _rows(R_lb, p_lc, pims, p_BC, 2)
        for i, block in enumerate(g_blocks):
            A[6 * i:6 * i + 6, 3 * n:3 * n + 2] = block @ basis
            y[6 * i:6 * i + 6] -= block @ g
        if known is not None:
            y -= A[:, -1] * known
            A = A[:, :-1]
        x = np.linalg.lstsq(A, y, rcond=None)[0]
        residual = float(np.sqrt(np.mean((A @ x - y) ** 2)))
        g = g + basis @ x[3 * n:3 * n + 2]
        g = magnitude * g / np.linalg.norm(g)
        velocities = x[:3 * n].reshape(n, 3)
        scale = float(x[-1]) if known is None else float(known)
    if known is not None:
        return velocities, g, scale, residual, 0.0
    dof = max(len(y) - len(x), 1)
    variance = float(np.sum((A @ x - y) ** 2)) / dof
    scale_var = variance * np.linalg.pinv(A.T @ A)[-1, -1]
    return velocities, g, scale, residual, float(np.sqrt(scale_var) / max(abs(scale), 1e-12))


def align(R_lc: np.ndarray, p_lc: np.ndarray, windows: list[ImuWindow],
          params: gtsam.PreintegrationCombinedParams, T_BC: np.ndarray,
          gravity: float, scale: tuple[float, float] | None = None) -> Alignment:
    """Steps 1-3 for the camera poses of one SfM window and the IMU between its frames
    (``windows[i]`` spans frames i and i+1). ``scale``: a known metric scale and its
    relative deviation (from stereo depth), held in step 3 instead of solved for."""
    R_lb = body_rotations(R_lc, T_BC)
    p_BC = T_BC[:3, 3]
    gyro_bias, rotation_residual = solve_gyro_bias(R_lb, windows, params)
    bias = gtsam.imuBias.ConstantBias(np.zeros(3), gyro_bias)
    pims = [preintegrate(params, bias, *window) for window in windows]
    _, g_free, _ = linear_alignment(R_lb, p_lc, pims, p_BC)
    norm_error = abs(np.linalg.norm(g_free) - gravity) / gravity
    velocities, g, found, residual, scale_std = refine_gravity(
        R_lb, p_lc, pims, p_BC, g_free, gravity, None if scale is None else scale[0])
    if scale is not None:
        scale_std = scale[1]
    return Alignment(found, g, velocities, gyro_bias, pims, float(norm_error), residual,
                     scale_std, rotation_residual)
