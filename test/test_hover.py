"""A hover: the rig moves a few centimetres a second, and the front-end's tracks end
after a second or two, before they span a degree of parallax inside the fixed-lag
window (or, with few tracks, at all). A starved graph takes the tracks with the most
parallax down to ``tracks.starved_min_parallax_deg``, so the state is not left to the
IMU alone."""
import numpy as np
import pytest

from vio_backend.core.config import Config, ConfigError
from vio_backend.core.estimator import Estimator
from vio_backend.core.types import TrackingState
from vio_backend.eval.metrics import ate
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import synthetic_recording
from vio_backend.sim.features import TrackParams
from vio_backend.sim.trajectory import flight

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def hover():
    # up to about 7 cm/s, gentle turns, the generator's default 1.5 s mean track life
    return synthetic_recording(Config(), TrackParams(), seed=13, duration_s=30.0,
                               spec=flight(speed_scale=0.05, rotation_scale=0.1))


def run(recording, **values):
    estimator = Estimator(Config(values))
    return estimator, feed.run(estimator, recording)


def test_a_hover_stays_tracked_where_the_usual_parallax_starves_the_window(hover):
    estimator, outputs = run(hover, backend="fixed_lag")
    tracked = [i for i, o in enumerate(outputs) if o.state == TrackingState.TRACKING]
    assert tracked, "vision never held the state"
    assert all(o.state == TrackingState.TRACKING for o in outputs[tracked[0]:])
    assert estimator.stats.tracks_low_parallax > 0
    assert ate(trajectory_of(outputs), hover.groundtruth).rmse_m < 0.2
    last = outputs[-1].estimate
    truth = hover.groundtruth
    at = int(np.searchsorted(truth.t_ns, last.t_ns))
    assert truth.t_ns[at] == last.t_ns
    assert np.linalg.norm(last.v_W - truth.velocities[at]) < 0.1


def test_without_the_lower_parallax_the_hover_drifts_on_the_imu(hover):
    estimator, outputs = run(hover, backend="fixed_lag", **{"tracks.starved_below": 0})
    _, with_rule = run(hover, backend="fixed_lag")
    assert estimator.stats.tracks_low_parallax == 0
    lost = [o.estimate.t_ns for o in outputs if o.state == TrackingState.LOST]
    assert len(lost) >= 3 and lost[-1] - lost[0] >= 0.6e9  # the IMU alone, for a while
    assert (ate(trajectory_of(outputs), hover.groundtruth).rmse_m
            > 1.2 * ate(trajectory_of(with_rule), hover.groundtruth).rmse_m)


@pytest.fixture(scope="module")
def sparse_hover():
    # a sparse front-end: 20 tracks per image
    return synthetic_recording(Config(), TrackParams(target_per_frame=20), seed=4,
                               duration_s=30.0, spec=flight(speed_scale=0.05, rotation_scale=0.1))


def test_isam2_takes_lower_parallax_when_starved_too(sparse_hover):
    """iSAM2 keeps every keyframe of a track, but 20 tracks of 1.5 s in a hover still
    rarely reach a degree: without the rule the state is left to the IMU for most of
    the run and ends metres off."""
    estimator, outputs = run(sparse_hover, backend="isam2")
    assert estimator.stats.tracks_low_parallax > 0
    assert not any(o.state == TrackingState.LOST for o in outputs)
    assert ate(trajectory_of(outputs), sparse_hover.groundtruth).rmse_m < 0.25
    estimator, outputs = run(sparse_hover, backend="isam2", **{"tracks.starved_below": 0})
    assert sum(o.state == TrackingState.LOST for o in outputs) > 20
    assert ate(trajectory_of(outputs), sparse_hover.groundtruth).rmse_m > 2.0


def test_a_sparse_hover_takes_lower_parallax_after_a_while_without_vision(sparse_hover):
    """No track reaches a degree after the rest start, so vision never holds the state,
    and the rule, which waits for that, would never apply: it applies after
    ``tracks.starved_wait_s`` in motion."""
    estimator, outputs = run(sparse_hover, backend="fixed_lag")
    assert estimator.stats.tracks_low_parallax > 0
    assert sum(o.state == TrackingState.TRACKING for o in outputs) > 0.7 * len(outputs)
    assert ate(trajectory_of(outputs), sparse_hover.groundtruth).rmse_m < 0.25
    estimator, outputs = run(sparse_hover, backend="fixed_lag",
                             **{"tracks.starved_wait_s": 3600.0})
    assert sum(o.state == TrackingState.INITIALIZING for o in outputs) > 0.7 * len(outputs)
    assert ate(trajectory_of(outputs), sparse_hover.groundtruth).rmse_m > 1.0


def test_a_starved_parallax_above_the_usual_one_is_refused():
    with pytest.raises(ConfigError, match=r"'tracks.starved_min_parallax_deg': must not exceed "
                                          r"tracks.min_parallax_deg \(1.0\)"):
        Config({"tracks.starved_min_parallax_deg": 2.0})
