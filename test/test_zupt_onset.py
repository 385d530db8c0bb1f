"""Zero-velocity updates and a gentle start of motion: none lands on a moving rig.

A corridor flight leaves its 3 s rest along a quintic ramp, so for the first half second
its acceleration and its image flow are tiny and the rest test still passes. A zero
velocity imposed then pulls the scale and the accelerometer bias, and a cruise never
accelerates enough to correct them. ``zupt.confirm_s`` makes each update wait until the
later keyframes' rest tests have passed too. Noise-free recordings (IMU and pixels) keep
the effect apart from noise: with updates at once the run's ATE is several times worse.

The updates are read from what the graph receives: a zero-velocity update is the only
``BetweenFactorPose3`` the estimator adds.
"""
from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from vio_backend.core.config import Config, ConfigError
from vio_backend.core.estimator import Estimator, default_backend_factory
from vio_backend.eval.metrics import ate
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import synthetic_recording
from vio_backend.sim.features import TrackParams
from vio_backend.sim.trajectory import SyntheticTrajectory, flight

SPEC = replace(flight(0.05, 0.1), cruise=(1.0, 0.0, 0.0))
BACKENDS = ["fixed_lag", "isam2"]


@pytest.fixture(scope="module")
def corridor():
    return synthetic_recording(Config(), TrackParams(target_per_frame=60, pixel_noise=0.0),
                               seed=1, duration_s=12.0, spec=SPEC, imu_noise=False)


class _Spy:
    """Wraps the backend the estimator builds and keeps each zero-velocity update's
    keyframe stamp (from the stamps the backend was given with that keyframe)."""

    def __init__(self) -> None:
        self.stamps: dict[int, float] = {}
        self.updated: list[float] = []

    def factory(self, cfg: Config):
        backend = default_backend_factory(cfg)
        update = backend.update

        def spied(factors, values, timestamps, remove, affected=None):
            self.stamps.update(timestamps)
            for i in range(factors.size()):
                factor = factors.at(i)
                if isinstance(factor, gtsam.BetweenFactorPose3):
                    self.updated.append(self.stamps[factor.keys()[1]])
            return update(factors, values, timestamps, remove, affected)

        backend.update = spied
        return backend


def run(recording, cfg: Config) -> tuple[float, np.ndarray, Estimator]:
    """ATE, the true speed at every keyframe that got a zero-velocity update, and the
    estimator."""
    spy = _Spy()
    estimator = Estimator(cfg, spy.factory)
    outputs = feed.run(estimator, recording)
    t_ns = np.round(np.array(spy.updated) * 1e9).astype(np.int64)
    speeds = np.linalg.norm(SyntheticTrajectory(SPEC).at(t_ns).v_W, axis=1)
    return ate(trajectory_of(outputs), recording.groundtruth).rmse_m, speeds, estimator


@pytest.mark.parametrize("backend", BACKENDS)
def test_no_zero_velocity_update_lands_after_the_motion_began(corridor, backend):
    error, speeds, estimator = run(corridor, Config({"backend": backend}))
    at_once, speeds_at_once, _ = run(corridor, Config({"backend": backend,
                                                       "zupt.confirm_s": 0.0}))
    print(f"{backend}: ATE {error:.4f} m with confirmation, {at_once:.4f} m at once; "
          f"speeds at the updates {np.round(speeds_at_once, 4)}")
    # the rest before the ramp still gets its updates (keyframes 0.3 s apart over 3 s)
    assert estimator.stats.zero_velocity_updates >= 5
    assert len(speeds) == estimator.stats.zero_velocity_updates
    assert np.all(speeds < 1e-3)
    # at once, the first keyframes of the ramp get one too, and the run pays for it
    assert np.max(speeds_at_once) > 0.02
    assert error < 0.02
    assert at_once > 3 * error


def test_a_rest_is_confirmed_only_while_it_holds(corridor):
    """The bookkeeping alone: keyframes at rest wait ``zupt.confirm_s``; a failed test
    withdraws every waiting one; a new graph forgets them."""
    estimator = Estimator(Config({"zupt.confirm_s": 0.5}))
    ms = 1_000_000
    assert estimator._confirmed_rest(1, 0, True) == []
    assert estimator._confirmed_rest(2, 300 * ms, True) == []
    # 0.6 s after keyframe 1 its rest is confirmed; no graph holds keyframe 0, so the
    # update, which joins keyframes 0 and 1, is not made
    assert estimator._confirmed_rest(3, 600 * ms, True) == []
    assert estimator._confirmed_rest(4, 900 * ms, False) == []  # 2 and 3 withdrawn
    assert estimator._confirmed_rest(5, 1500 * ms, True) == []
    assert estimator._rest_unconfirmed == [(5, 1500 * ms)]
    # at once, the keyframe being added gets its own update
    assert Estimator(Config({"zupt.confirm_s": 0.0}))._confirmed_rest(7, 0, True) == [7]


def test_a_confirmation_longer_than_the_window_is_refused():
    with pytest.raises(ConfigError, match=r"zupt.confirm_s.*below fixed_lag.lag_s \(1.0\)"):
        Config({"fixed_lag.lag_s": 1.0, "zupt.confirm_s": 1.0})
    Config({"backend": "isam2", "fixed_lag.lag_s": 1.0, "zupt.confirm_s": 1.0})
