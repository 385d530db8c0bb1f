"""The camera's clock against the IMU's (``camera.time_shift_s``): images stamped by a
camera clock behind the IMU's are placed on the IMU's clock before anything else, so a
known shift costs nothing and an ignored one costs the run's accuracy."""
from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import pytest

from vio_backend.core.config import Config, load_config
from vio_backend.core.estimator import Estimator, KeyframeOutput
from vio_backend.core.types import FeatureFrame, ImuSample
from vio_backend.eval.metrics import ate
from vio_backend.replay import run_replay, trajectory_of
from vio_backend.sim import command, feed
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


def test_a_bag_with_a_shifted_camera_clock_replays_on_one_clock(tmp_path):
    """End to end: ``simulate --fault camera-time-shift`` writes the shifted stamps,
    ``replay`` with the shift given reads them back onto the IMU's clock."""
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    bags = {}
    for name, faults in (("clean", []), ("shifted", ["--fault", "camera-time-shift:ms=25"])):
        bags[name] = tmp_path / name
        assert command.run(parser.parse_args([str(bags[name]), "--synthetic", "--duration",
                                              "12", "--seed", "3", *faults])) == 0
    clean = run_replay(bags["clean"], tmp_path / "clean_out", load_config(), stream=None)
    given = run_replay(bags["shifted"], tmp_path / "given_out",
                       load_config(None, {"camera.time_shift_s": 0.025}), stream=None)
    ignored = run_replay(bags["shifted"], tmp_path / "ignored_out", load_config(), stream=None)
    assert given.metrics["num_keyframes"] == clean.metrics["num_keyframes"] > 30
    assert given.metrics["ate_rmse_m"] == pytest.approx(clean.metrics["ate_rmse_m"], rel=1e-9)
    assert (tmp_path / "given_out" / "trajectory.tum").read_text() == (
        tmp_path / "clean_out" / "trajectory.tum").read_text()
    assert ignored.metrics["ate_rmse_m"] > 1.5 * clean.metrics["ate_rmse_m"]
