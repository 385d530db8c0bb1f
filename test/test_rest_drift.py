"""A 20 s rest in the middle of a synthetic flight: the zero-velocity handling keeps the
position still (drift < 5 cm); without it (``zupt.enabled: false``) the drift is larger.

The rig is exactly still from REST_START to REST_START + 20 s (the motion's time warp,
``MotionSpec.rest``), so any change of the estimated position over that span is drift. Both runs use
the package's parameter file, as ``vio-backend replay`` does.
"""
from __future__ import annotations

import numpy as np
import pytest

from vio_backend.core.config import load_config
from vio_backend.core.estimator import Estimator, KeyframeOutput
from vio_backend.core.types import TrackingState
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import synthetic_recording
from vio_backend.sim.features import TrackParams
from vio_backend.sim.trajectory import NS_PER_S, MotionSpec

pytestmark = pytest.mark.slow

REST_START_S = 10.0
REST_S = 20.0
SEED = 4


@pytest.fixture(scope="module")
def recording():
    spec = MotionSpec(rest=(REST_START_S, REST_S))
    return synthetic_recording(load_config(None), TrackParams(), SEED,
                               duration_s=REST_START_S + REST_S + 3.0, spec=spec)


def drift_over_rest(recording, outputs: list[KeyframeOutput]) -> float:
    """Distance between the estimated positions at the first and the last keyframe of the
    rest."""
    t0 = recording.imu_t_ns[0]
    begin = t0 + int(REST_START_S * NS_PER_S)
    end = begin + int(REST_S * NS_PER_S)
    still = [o.estimate.p_WB for o in outputs if begin <= o.estimate.t_ns <= end]
    assert len(still) > 20
    return float(np.linalg.norm(still[-1] - still[0]))


def test_zero_velocity_updates_hold_the_position_over_a_long_rest(recording):
    with_zupt = drift_over_rest(recording, feed.run(Estimator(load_config(None)), recording))
    without = drift_over_rest(recording, feed.run(
        Estimator(load_config(None, {"zupt.enabled": False})), recording))
    print(f"position drift over a {REST_S:g} s rest: {with_zupt * 100:.2f} cm with "
          f"zero-velocity updates, {without * 100:.2f} cm without")
    assert with_zupt < 0.05
    assert without > with_zupt


def _run_until(estimator: Estimator, recording, t_ns: int) -> list[KeyframeOutput]:
    outputs: list[KeyframeOutput] = []
    for event in feed.events(recording):
        if event.t_ns > t_ns:
            break
        outputs += (estimator.add_imu(event) if hasattr(event, "gyro")
                    else estimator.add_features(event))
    return outputs


def test_a_rig_standing_still_is_tracking_not_lost(recording):
    """Once the window has moved past the motion, no track has the parallax to join, but
    the zero-velocity updates hold the state: it stays TRACKING, and says why (it used to
    turn LOST a second after the last track left: an error in the node's diagnostics for
    a robot standing still)."""
    t0 = recording.imu_t_ns[0]
    settled = t0 + int((REST_START_S + 5.0) * NS_PER_S)  # the window has left the motion
    end = t0 + int((REST_START_S + REST_S) * NS_PER_S)
    estimator = Estimator(load_config(None))
    outputs = _run_until(estimator, recording, end - NS_PER_S)
    resting = [o for o in outputs if o.estimate.t_ns >= settled]
    assert len(resting) > 20
    assert {o.state for o in resting} == {TrackingState.TRACKING}
    assert estimator.stats.tracks_in_graph == 0  # vision holds nothing now
    assert estimator.reason == "at rest: zero-velocity updates"
