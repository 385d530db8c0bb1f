"""The synthetic trajectory: analytic derivatives against numerical differentiation, the
static start, the mid rest, the mount (body x up), the room-scale envelope and the
corridor's cruise."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vio_backend.core.geometry import so3_log
from vio_backend.sim.trajectory import (MotionSpec, SyntheticTrajectory, regular_stamps)

H = 1e-4  # central differences: truncation error ~ H² · (third derivative) ~ 1e-8
SPECS = [MotionSpec(), MotionSpec(static_s=1.0, rest=(15.0, 4.0)),
         MotionSpec(static_s=1.0, rest=(15.0, 4.0), cruise=(1.0, -0.3, 0.1))]


@pytest.mark.parametrize("spec", SPECS)
def test_derivatives_match_numerical_differentiation(spec: MotionSpec) -> None:
    trajectory = SyntheticTrajectory(spec)
    t = np.linspace(0.0, 40.0, 801) + 0.0123  # also straddles ramp and rest transitions
    state, ahead, behind = (trajectory.at_seconds(t + d) for d in (0.0, H, -H))
    np.testing.assert_allclose((ahead.p_W - behind.p_W) / (2 * H), state.v_W, atol=1e-7)
    np.testing.assert_allclose((ahead.v_W - behind.v_W) / (2 * H), state.a_W, atol=1e-6)
    omega = np.array([so3_log(Rb.T @ Ra) for Ra, Rb in zip(ahead.R_WB, behind.R_WB)]) / (2 * H)
    np.testing.assert_allclose(omega, state.omega_B, atol=1e-7)
    orthonormal = np.einsum("nji,njk->nik", state.R_WB, state.R_WB) - np.eye(3)
    assert np.abs(orthonormal).max() < 1e-12


def test_static_start_then_motion() -> None:
    state = SyntheticTrajectory().at_seconds(np.linspace(0.0, 3.0, 61))
    assert np.abs(state.v_W).max() == 0.0 and np.abs(state.a_W).max() == 0.0
    assert np.abs(state.omega_B).max() == 0.0
    # Body x points up (a resting IMU reads +g on x), so the camera (body z) is horizontal.
    np.testing.assert_allclose(state.R_WB[0][:, 0], [0.0, 0.0, 1.0], atol=1e-12)
    assert abs(state.R_WB[0][2, 2]) < 1e-12
    moving = SyntheticTrajectory().at_seconds(np.array([10.0]))
    assert np.linalg.norm(moving.v_W) > 0.1


def test_rest_in_the_middle_is_exactly_still() -> None:
    trajectory = SyntheticTrajectory(MotionSpec(rest=(20.0, 5.0)))
    rest = trajectory.at_seconds(np.linspace(20.0, 25.0, 101))
    assert np.abs(rest.v_W).max() == 0.0 and np.abs(rest.omega_B).max() == 0.0
    assert np.abs(rest.a_W).max() == 0.0
    assert np.ptp(rest.p_W, axis=0).max() == 0.0
    after = trajectory.at_seconds(np.array([30.0]))
    assert np.linalg.norm(after.v_W) > 0.05


def test_warp_replays_the_unwarped_path_later() -> None:
    """A rest warped in delays the path by its length plus one transition and leaves it
    unchanged: the warped flight at t is the plain flight at τ(t) (what the start-in-motion
    benchmark relies on to score both runs over one stretch of the path)."""
    plain = MotionSpec(static_s=-4.0)
    warped = SyntheticTrajectory(replace(plain, rest=(0.0, 3.0)))
    t = np.linspace(0.0, 30.0, 601)
    tau, dtau, _ = warped.warp(t)
    assert np.all(np.diff(tau) > -1e-12) and np.all((dtau > -1e-12) & (dtau <= 1.0))
    after = t >= 3.0 + plain.rest_transition_s
    np.testing.assert_allclose(tau[after], t[after] - 3.0 - plain.rest_transition_s, atol=1e-9)
    np.testing.assert_allclose(warped.at_seconds(t).p_W,
                               SyntheticTrajectory(plain).at_seconds(tau).p_W, atol=1e-9)


def test_room_scale_motion() -> None:
    state = SyntheticTrajectory().at_seconds(np.linspace(0.0, 300.0, 30001))
    speed = np.linalg.norm(state.v_W, axis=1)
    assert 1.0 < speed.max() < 1.6
    assert np.abs(state.p_W[:, :2]).max() < 2.5       # walls are 5 m from the centre
    assert 0.5 < state.p_W[:, 2].min() and state.p_W[:, 2].max() < 3.5  # 4 m high room
    yaw_of_view = np.unwrap(np.arctan2(state.R_WB[:, 1, 2], state.R_WB[:, 0, 2]))
    assert np.ptp(yaw_of_view) > np.pi  # the camera sees different walls


def test_a_cruise_is_constant_velocity_after_the_ramp() -> None:
    """A corridor flight without swings: still for the static start, then the ramp, then
    exactly the cruise velocity, with no acceleration for the IMU to see."""
    spec = MotionSpec(x=(), y=(), z=(), yaw=(), pitch=(), roll=(), cruise=(1.2, 0.0, 0.0))
    trajectory = SyntheticTrajectory(spec)
    still = trajectory.at_seconds(np.linspace(0.0, spec.static_s, 31))
    assert np.abs(still.v_W).max() == 0.0 and np.ptp(still.p_W, axis=0).max() == 0.0
    end_of_ramp = spec.static_s + spec.ramp_s
    cruise = trajectory.at_seconds(np.linspace(end_of_ramp, 40.0, 201))
    np.testing.assert_allclose(cruise.v_W, np.tile([1.2, 0.0, 0.0], (201, 1)), atol=1e-12)
    assert np.abs(cruise.a_W).max() == 0.0 and np.abs(cruise.omega_B).max() == 0.0
    # the ramp covers half its length at the cruise speed, then 1.2 m each second
    np.testing.assert_allclose(cruise.p_W[:, 0] - spec.center[0],
                               1.2 * (0.5 * spec.ramp_s + np.linspace(0.0, 40.0 - end_of_ramp,
                                                                      201)), atol=1e-9)


def test_integer_stamps() -> None:
    trajectory = SyntheticTrajectory()
    t = regular_stamps(trajectory.t0_ns, trajectory.t0_ns + 10**9, 200.0)
    assert len(t) == 201 and t.dtype == np.int64 and set(np.diff(t)) == {5_000_000}
    assert regular_stamps(0, 10**9, 3.0).tolist() == [0, 333333333, 666666667, 10**9]
    state = trajectory.at(t)
    np.testing.assert_array_equal(state.t_ns, t)
