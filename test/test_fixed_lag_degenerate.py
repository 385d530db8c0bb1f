"""A window whose system is not positive definite is solved, not restarted.

A landmark seen along one ray has no depth: its block of the window's information is
singular, and Cholesky stops with GTSAM's "Indeterminate linear system". That happens in
flight when a point seen with little parallax (a corridor's forward motion, a starved
window) loses an observation to the gate. The fixed-lag window then eliminates again
with a weak pull of every variable towards where it is, in the solve and when the
landmark leaves with a marginalization: the poses come out as if the point were not
there, instead of the estimator restarting the graph and losing its tracks.
"""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from vio_backend.core.config import Config
from vio_backend.core.fixed_lag_backend import FixedLagBackend

K = gtsam.Cal3_S2(458.0, 457.0, 0.0, 367.0, 248.0)
# a solved pose is known to about a milliradian and a millimetre
POSE_SIGMA = gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)
STEP = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 0.2]))  # along the optical axis
POINT = np.array([0.3, -0.2, 5.0])


def chain(backend: FixedLagBackend, keyframes: range, with_point: bool) -> None:
    """Poses 0.2 m apart along z, one per second, a prior on the first; with
    ``with_point`` one pixel measurement of POINT from the first pose only."""
    for k in keyframes:
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        pose = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 0.2 * k]))
        values.insert(X(k), pose)
        stamps = {X(k): float(k)}
        if k == 0:
            factors.add(gtsam.PriorFactorPose3(X(0), pose, POSE_SIGMA))
            if with_point:
                uv = gtsam.PinholeCameraCal3_S2(pose, K).project(POINT)
                factors.add(gtsam.GenericProjectionFactorCal3_S2(
                    uv, gtsam.noiseModel.Isotropic.Sigma(2, 1.0), X(0), L(0), K))
                values.insert(L(0), 1.2 * POINT)  # on its ray, 1 m too deep
                stamps[L(0)] = 0.0
        else:
            factors.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), STEP, POSE_SIGMA))
        backend.update(factors, values, stamps, [])


def assert_close(cov: np.ndarray, reference: np.ndarray) -> None:
    """Within 1 % of the reference, entry by entry (of its largest for the zeros)."""
    np.testing.assert_allclose(cov, reference, rtol=1e-2, atol=1e-2 * np.abs(reference).max())


def window() -> FixedLagBackend:
    return FixedLagBackend(Config({"backend": "fixed_lag", "fixed_lag.lag_s": 2.0}))


def test_a_point_without_depth_is_solved_with_the_pull():
    backend, reference = window(), window()
    chain(backend, range(2), with_point=True)
    chain(reference, range(2), with_point=False)
    assert backend.regularized == 2  # each solve
    assert_close(backend.joint_covariance([X(1)]), reference.joint_covariance([X(1)]))
    # the pull keeps the depth where it was put, 1 m beyond the truth, on its ray
    depth = backend.estimate.atPoint3(L(0))[2]
    assert depth == pytest.approx(POINT[2] + 1.0, abs=0.05)


def test_a_point_without_depth_leaves_with_a_marginalization():
    backend, reference = window(), window()
    chain(backend, range(3), with_point=True)
    chain(reference, range(5), with_point=False)
    before = backend.regularized
    chain(backend, range(3, 4), with_point=True)  # the first pose and the point leave
    assert not backend.estimate.exists(L(0))
    assert backend.regularized == before + 2  # its solve and its marginalization
    chain(backend, range(4, 5), with_point=True)
    assert backend.regularized == before + 2  # regular again
    newest = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 0.8]))
    assert backend.estimate.atPose3(X(4)).equals(newest, 1e-9)
    assert_close(backend.joint_covariance([X(4)]), reference.joint_covariance([X(4)]))
