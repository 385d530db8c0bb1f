"""The estimator on synthetic recordings with known truth (no bag, no messages)."""
import gtsam
import numpy as np
import pytest

from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.core.isam2_backend import Isam2Backend, SolverError
from vio_backend.core.types import TrackingState
from vio_backend.eval.metrics import ate
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import synthetic_recording
from vio_backend.sim.features import TrackParams
from vio_backend.sim.trajectory import MotionSpec

pytestmark = pytest.mark.slow

CFG = Config()


@pytest.fixture(scope="module")
def room_30s():
    recording = synthetic_recording(CFG, TrackParams(), seed=3, duration_s=30.0)
    estimator = Estimator(CFG)
    outputs = feed.run(estimator, recording)
    return recording, estimator, outputs


def _final_error(estimate, recording, alignment):
    """Position error of one estimate in the ground-truth frame (estimates start at yaw 0
    and the origin; ``alignment`` is the ATE's SE(3) alignment of the tracked run)."""
    truth = recording.groundtruth.interpolate(np.array([estimate.t_ns]))
    aligned = alignment.rotation @ estimate.p_WB + alignment.translation
    return float(np.linalg.norm(aligned - truth.positions[0]))


def test_room_run_is_accurate_and_clean(room_30s):
    recording, estimator, outputs = room_30s
    assert estimator.stats.solver_failures == 0
    assert estimator.state == TrackingState.TRACKING
    result = ate(trajectory_of(outputs), recording.groundtruth)
    assert result.rmse_m < 0.05
    assert result.coverage > 0.85  # from initialization (after 1 s of rest) to the end
    assert all(np.all(np.isfinite(o.estimate.pose_cov)) for o in outputs)


def test_vision_constrains_the_estimate(room_30s):
    """The same recording with every image emptied drifts far more: the smart factors are
    not silently degenerate."""
    recording, _, outputs = room_30s
    alignment = ate(trajectory_of(outputs), recording.groundtruth)
    with_vision = _final_error(outputs[-1].estimate, recording, alignment)
    blind = Estimator(CFG)
    feed.run(blind, recording, keep_features=False)
    propagated = blind.imu_estimate()
    assert propagated is not None
    without_vision = _final_error(propagated, recording, alignment)
    assert with_vision < 0.05
    assert without_vision > 20 * with_vision


def test_gyro_bias_is_within_20_percent_after_30_s(room_30s):
    recording, _, outputs = room_30s
    truth = recording.groundtruth.gyro_biases[-1]
    error = np.abs(outputs[-1].estimate.bias_gyro - truth)
    assert np.all(error < 0.2 * np.abs(truth))


def test_a_drifting_gyro_bias_is_tracked():
    """With a bias random walk large enough to move the bias by ~0.01 rad/s in 30 s, the
    final estimate follows the final truth, not the value found at rest."""
    cfg = CFG.with_values({"imu.gyroscope_random_walk": 1e-3, "imu.random_walk_inflation": 1.0})
    recording = synthetic_recording(cfg, TrackParams(), seed=3, duration_s=30.0)
    outputs = feed.run(Estimator(cfg), recording)
    biases = recording.groundtruth.gyro_biases
    drift = np.linalg.norm(biases[-1] - biases[0])
    error = np.linalg.norm(outputs[-1].estimate.bias_gyro - biases[-1])
    assert drift > 0.005
    assert error < 0.2 * drift
    assert error < 0.2 * np.linalg.norm(biases[-1])


def test_long_static_start_stays_well_posed():
    """20 s at rest before moving: the zero-velocity updates keep the IMU-only chain well
    conditioned (no solver failure) and the position from drifting."""
    recording = synthetic_recording(CFG, TrackParams(), seed=5, duration_s=28.0,
                                    spec=MotionSpec(static_s=20.0))
    estimator = Estimator(CFG)
    outputs = feed.run(estimator, recording)
    assert estimator.stats.solver_failures == 0
    assert estimator.stats.zero_velocity_updates > 40
    t0 = recording.groundtruth.t_ns[0]
    at_rest = [o.estimate for o in outputs if o.estimate.t_ns < t0 + 19 * 10**9]
    drift = max(np.linalg.norm(e.p_WB - at_rest[0].p_WB) for e in at_rest)
    assert drift < 0.01
    result = ate(trajectory_of(outputs), recording.groundtruth)
    assert result.rmse_m < 0.05


def test_waits_for_rest_and_says_why():
    """With init.mode rest, a bag that is moving from its first second never starts."""
    recording = synthetic_recording(CFG, TrackParams(), seed=6, duration_s=6.0,
                                    spec=MotionSpec(static_s=0.0, ramp_s=0.5))
    estimator = Estimator(Config({"init.mode": "rest"}))
    outputs = feed.run(estimator, recording)
    assert outputs == []
    assert estimator.state == TrackingState.WAITING_FOR_REST
    assert estimator.reason.startswith("waiting for the rig to rest: ")


class FailingOnce:
    """An iSAM2 backend whose n-th update raises as GTSAM does on an indeterminate system."""

    updates = 0

    def __init__(self, cfg, fail_at):
        self.inner = Isam2Backend(cfg)
        self.fail_at = fail_at

    def update(self, factors, values, timestamps, remove, affected=None):
        FailingOnce.updates += 1
        if FailingOnce.updates == self.fail_at:
            raise SolverError("Indeterminate linear system detected near x40")
        return self.inner.update(factors, values, timestamps, remove, affected)

    @property
    def estimate(self):
        return self.inner.estimate

    def joint_covariance(self, keys):
        return self.inner.joint_covariance(keys)


def test_solver_failure_is_recovered_without_losing_the_trajectory(room_30s):
    recording, _, clean = room_30s
    FailingOnce.updates = 0
    estimator = Estimator(CFG, backend_factory=lambda cfg: FailingOnce(cfg, fail_at=120))
    outputs = feed.run(estimator, recording)
    assert estimator.stats.solver_failures == 1
    assert "Indeterminate" in estimator.stats.last_error
    assert estimator.state == TrackingState.TRACKING  # back after RECOVERING
    steps = [np.linalg.norm(b.estimate.p_WB - a.estimate.p_WB) for a, b in zip(outputs, outputs[1:])]
    assert max(steps) < 0.3  # no jump at the restart: it starts from the last good state
    assert len(outputs) >= 0.95 * len(clean)
    assert ate(trajectory_of(outputs), recording.groundtruth).rmse_m < 0.1


def test_sixty_second_room_trajectory_within_5_cm():
    recording = synthetic_recording(CFG, TrackParams(), seed=1, duration_s=60.0)
    estimator = Estimator(CFG)
    result = ate(trajectory_of(feed.run(estimator, recording)), recording.groundtruth)
    assert estimator.stats.solver_failures == 0
    assert result.rmse_m <= 0.05


class DivergingOnce(FailingOnce):
    """An iSAM2 backend whose n-th solution puts the newest velocity at 30 m/s."""

    def update(self, factors, values, timestamps, remove, affected=None):
        FailingOnce.updates += 1
        slots = self.inner.update(factors, values, timestamps, remove, affected)
        self.bad = FailingOnce.updates == self.fail_at
        self.newest = max((k for k in values.keys() if gtsam.Symbol(k).chr() == ord("v")),
                          default=None)
        return slots

    @property
    def estimate(self):
        estimate = self.inner.estimate
        if getattr(self, "bad", False) and self.newest is not None:
            estimate = gtsam.Values(estimate)
            estimate.update(self.newest, np.array([30.0, 0.0, 0.0]))
        return estimate


def test_divergence_is_detected_counted_and_recovered_from_before_it(room_30s):
    recording, _, clean = room_30s
    FailingOnce.updates = 0
    estimator = Estimator(CFG, backend_factory=lambda cfg: DivergingOnce(cfg, fail_at=120))
    outputs = feed.run(estimator, recording)
    assert estimator.stats.divergences == 1
    assert estimator.stats.last_error.startswith("divergence: ")
    states = [o.state for o in outputs]
    first = states.index(TrackingState.RECOVERING)
    assert all(s == TrackingState.RECOVERING for s in states[first:first + 3])
    assert estimator.state == TrackingState.TRACKING
    assert max(np.linalg.norm(o.estimate.v_W) for o in outputs) < 3.0  # 30 m/s never published
    # the restart bridges the 0.5 s look-back at constant velocity and drops the tracks:
    # a few centimetres more than the clean run's 2 cm, not metres
    assert ate(trajectory_of(outputs), recording.groundtruth).rmse_m < 0.2


def test_isam2_forgets_ended_tracks_whose_factors_are_settled():
    """iSAM2 keeps an ended track's factor for good, but the estimator looks at the track
    only while the post-solve gate may still change it: what it walks per keyframe does
    not grow with the length of the run (it did, by every track that ever ended)."""
    cfg = Config({"backend": "isam2"})
    recording = synthetic_recording(cfg, TrackParams(), seed=4, duration_s=20.0)
    estimator = Estimator(cfg)
    walked = []
    changes = estimator.vision.changes

    def counting(*args, **kwargs):
        result = changes(*args, **kwargs)
        walked.append(len(estimator.vision.ended))
        return result

    estimator.vision.changes = counting
    outputs = feed.run(estimator, recording)
    assert estimator.stats.solver_failures == 0
    assert estimator._backend.num_factors() > 1000  # ended tracks' factors stay
    assert len(walked) > 100 and max(walked) <= 20
    assert ate(trajectory_of(outputs), recording.groundtruth).rmse_m < 0.05
