"""The camera's clock against the IMU's (``camera.time_shift_s``): images stamped by a
camera clock behind the IMU's are placed on the IMU's clock before anything else, so a
known shift costs nothing and an ignored one costs the run's accuracy."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator, KeyframeOutput
from vio_backend.core.types import FeatureFrame, ImuSample
from vio_backend.eval.metrics import ate
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import Recording, synthetic_recording
from vio_backend.sim.features import TrackParams

SHIFT_NS = 30_000_000  # t_imu = t_cam + 30 ms


@pytest.fixture(scope="module")
def recording() -> Recording:
    return synthetic_recording(Config(), TrackParams(), seed=2, duration_s=16.0)


def run(recording: Recording, camera_behind_ns: int, shift_s: float) -> list[KeyframeOutput]:
    """Every image stamped ``camera_behind_ns`` early, delivered when it was taken."""
    estimator = Estimator(Config({"camera.time_shift_s": shift_s}))
    outputs: list[KeyframeOutput] = []
    for event in feed.events(recording):
        if isinstance(event, ImuSample):
            outputs += estimator.add_imu(event)
        else:
            assert isinstance(event, FeatureFrame)
            outputs += estimator.add_features(replace(event, t_ns=event.t_ns - camera_behind_ns))
    return outputs


def test_a_known_time_shift_gives_the_run_on_a_common_clock(recording):
    clean = run(recording, 0, 0.0)
    compensated = run(recording, SHIFT_NS, SHIFT_NS / 1e9)
    assert len(compensated) == len(clean) > 50
    # the keyframes are on the IMU's clock: the stamps of the images' exposure
    assert [o.estimate.t_ns for o in compensated] == [o.estimate.t_ns for o in clean]
    np.testing.assert_allclose([o.estimate.p_WB for o in compensated],
                               [o.estimate.p_WB for o in clean], atol=1e-9)


def test_an_ignored_time_shift_costs_accuracy(recording):
    clean = ate(trajectory_of(run(recording, 0, 0.0)), recording.groundtruth).rmse_m
    ignored = ate(trajectory_of(run(recording, SHIFT_NS, 0.0)), recording.groundtruth).rmse_m
    assert clean < 0.04
    assert ignored > 2.0 * clean
