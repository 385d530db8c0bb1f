"""Starts in motion through the estimator: a bag already moving at its first sample, a
reset in flight, a gentle cruise that must not pass for rest, and init.mode rest.

Flights come from ``trajectory.flight`` with ``moving_start``: the motion is in full swing
at t = 0, so there is no rest to start from.
"""
from __future__ import annotations

import numpy as np
import pytest

from vio_backend.core import dynamic_init
from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.core.types import TrackingState
from vio_backend.eval.metrics import ate
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import synthetic_recording
from vio_backend.sim.features import TrackParams
from vio_backend.sim.trajectory import NS_PER_S, flight

pytestmark = pytest.mark.slow

CFG = Config()


def handover_errors(output, recording) -> tuple[float, float]:
    """Velocity error [m/s] (body frame) and tilt error [deg] of the first published state."""
    est, gt = output.estimate, recording.groundtruth
    j = int(np.searchsorted(gt.t_ns, est.t_ns))
    R_true = gt.interpolate(gt.t_ns[j:j + 1]).rotations()[0]
    dv = float(np.linalg.norm(est.R_WB.T @ est.v_W - R_true.T @ gt.velocities[j]))
    up = np.array([0.0, 0.0, 1.0])
    tilt = float(np.degrees(np.arccos(np.clip((est.R_WB.T @ up) @ (R_true.T @ up), -1, 1))))
    return dv, tilt


@pytest.mark.parametrize("seed", [1, 2])
def test_a_moving_bag_starts_in_motion_within_2_s(seed):
    recording = synthetic_recording(CFG, TrackParams(), seed, duration_s=20.0,
                                    spec=flight(moving_start=True))
    estimator = Estimator(CFG)
    outputs = feed.run(estimator, recording)
    info = estimator.init_info
    assert info is not None and info.mode_used == "motion"
    assert (outputs[0].estimate.t_ns - recording.frames[0].t_ns) * 1e-9 <= 2.0
    assert info.scale_sigma <= 0.10 and info.pair_inliers > 0
    dv, tilt = handover_errors(outputs[0], recording)
    assert dv < 0.1 and tilt < 1.0
    assert estimator.stats.divergences == 0 and estimator.stats.solver_failures == 0
    assert estimator.state == TrackingState.TRACKING
    assert ate(trajectory_of(outputs), recording.groundtruth).rmse_m < 0.08


@pytest.mark.parametrize("tracks", [30, 20])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_sparse_tracks_start_in_motion(seed, tracks):
    """A sparse front-end (30 or 20 tracks per image): its points, triangulated from a
    pair of little parallax, reproject several pixels off in the window's far frames, and
    a PnP gate at the pixel noise refused every window (the run waited for a rest that
    never came). With 20 tracks, few of which live from one frame to a frame 1 s later,
    no pair shared the 20 tracks once asked, and a frame rarely saw 10 of the pair's
    points: none of the three 20-track flights started. The start comes later than with
    100 tracks, but from the data."""
    recording = synthetic_recording(CFG, TrackParams(target_per_frame=tracks), seed,
                                    duration_s=16.0, spec=flight(moving_start=True))
    estimator = Estimator(CFG)
    outputs = feed.run(estimator, recording)
    info = estimator.init_info
    assert info is not None and info.mode_used == "motion", estimator.reason
    assert (outputs[0].estimate.t_ns - recording.frames[0].t_ns) * 1e-9 <= 3.5
    dv, tilt = handover_errors(outputs[0], recording)
    assert dv < 0.1 and tilt < 1.0
    assert estimator.state == TrackingState.TRACKING
    assert ate(trajectory_of(outputs), recording.groundtruth).rmse_m < 0.06


def test_a_reset_in_flight_starts_again_in_motion():
    recording = synthetic_recording(CFG, TrackParams(), seed=3, duration_s=20.0,
                                    spec=flight(moving_start=True))
    estimator = Estimator(CFG)
    reset_ns = recording.imu_t_ns[0] + 10 * NS_PER_S
    outputs, after = [], []
    done = False
    for event in feed.events(recording):
        if not done and event.t_ns >= reset_ns:
            estimator.reset("reset requested")
            done = True
        produced = (estimator.add_imu(event) if hasattr(event, "acc")
                    else estimator.add_features(event))
        (after if done else outputs).extend(produced)
    assert estimator.stats.resets == 1
    info = estimator.init_info
    assert info is not None and info.mode_used == "motion"
    assert 0.0 < (after[0].estimate.t_ns - reset_ns) * 1e-9 <= 2.5
    dv, tilt = handover_errors(after[0], recording)
    assert dv < 0.1 and tilt < 1.0
    assert estimator.state == TrackingState.TRACKING
    assert ate(trajectory_of(after), recording.groundtruth).rmse_m < 0.08


def test_rest_mode_never_starts_a_moving_bag_and_says_why():
    recording = synthetic_recording(CFG, TrackParams(), seed=1, duration_s=8.0,
                                    spec=flight(moving_start=True))
    estimator = Estimator(Config({"init.mode": "rest"}))
    assert feed.run(estimator, recording) == []
    assert estimator.init_info is None
    assert estimator.state == TrackingState.WAITING_FOR_REST
    assert estimator.reason.startswith("waiting for the rig to rest: ")


def test_a_gentle_cruise_is_never_started_from_a_wrong_rest():
    """Slow turns (up to ~0.2 rad/s) at half speed: the images veto rest, so the start is
    in motion or not at all, and a start in motion holds the ATE bound."""
    recording = synthetic_recording(CFG, TrackParams(), seed=4, duration_s=20.0,
                                    spec=flight(speed_scale=0.5, rotation_scale=0.2,
                                                moving_start=True))
    estimator = Estimator(CFG)
    outputs = feed.run(estimator, recording)
    info = estimator.init_info
    if info is None:
        assert estimator.reason.startswith("waiting for motion or rest: ")
        return
    assert info.mode_used == "motion"
    assert ate(trajectory_of(outputs), recording.groundtruth).rmse_m < 0.1


def test_a_slow_sparse_flight_never_starts_from_a_miniature(monkeypatch):
    """30 tracks per image, speed 0.4, gentle turns (seed 2): the first window that passes
    every earlier test is a miniature of the scene (its marginal says 8 %), and the run
    started from it ends 0.13 m off (1.07 m before sparse reference pairs were tried,
    from an earlier miniature). With the miniature checks that window is refused, the
    start comes 2.5 s later from the real scale, and the run holds the bound (0.032 m)."""
    recording = synthetic_recording(CFG, TrackParams(target_per_frame=30), seed=2,
                                    duration_s=30.0, spec=flight(0.4, 0.5, moving_start=True))
    estimator = Estimator(CFG)
    outputs = feed.run(estimator, recording)
    assert estimator.init_info is not None and estimator.init_info.mode_used == "motion"
    assert ate(trajectory_of(outputs), recording.groundtruth).rmse_m < 0.1

    monkeypatch.setattr(dynamic_init, "MAX_SCALE_DISAGREEMENT", np.inf)
    unchecked = Estimator(Config({"init.min_range_lever_arms": 0.0}))
    early = feed.run(unchecked, recording)
    assert (early[0].estimate.t_ns - outputs[0].estimate.t_ns) * 1e-9 <= -2.0
    assert ate(trajectory_of(early), recording.groundtruth).rmse_m > 0.1
