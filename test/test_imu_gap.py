"""IMU gaps in flight: bridged with the tracks going on, or restarted when too long."""
import numpy as np
import pytest

from vio_backend.core.config import Config
from vio_backend.core.covariance import pose_cov_gtsam_to_ros
from vio_backend.core.estimator import Estimator
from vio_backend.core.types import ImuSample, TrackingState
from vio_backend.eval.consistency import PublishedPose, pose_nees
from vio_backend.eval.metrics import ate, chi2_band
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import synthetic_recording
from vio_backend.sim.features import TrackParams

pytestmark = pytest.mark.slow

CFG = Config()
GAP_AT_S, GAP_S = 12.0, 0.5


@pytest.fixture(scope="module")
def recording():
    return synthetic_recording(CFG, TrackParams(), seed=3, duration_s=20.0)


def run_with_gap(cfg, recording):
    """Every output of a run whose IMU is silent for GAP_S from GAP_AT_S on."""
    t0 = int(recording.imu_t_ns[0])
    lo, hi = t0 + int(GAP_AT_S * 1e9), t0 + int((GAP_AT_S + GAP_S) * 1e9)
    estimator = Estimator(cfg)
    outputs = feed.run(estimator, recording,
                       skip=lambda e: isinstance(e, ImuSample) and lo <= e.t_ns < hi)
    return estimator, outputs, hi


@pytest.fixture(scope="module")
def clean_ate(recording):
    return ate(trajectory_of(feed.run(Estimator(CFG), recording)), recording.groundtruth).rmse_m


def test_a_half_second_gap_is_bridged_without_restart(recording, clean_ate):
    estimator, outputs, gap_end = run_with_gap(CFG, recording)
    stats = estimator.stats
    assert (stats.imu_gaps, stats.imu_gap_restarts, stats.resets) == (1, 0, 0)
    assert stats.relocalized == 1  # the points seen before the gap place the keyframe
    bridged = [o for o in outputs if o.reason.startswith("bridged an IMU gap of")]
    assert len(bridged) == 1
    # the silence between the samples either side: the gap plus one sample spacing
    assert float(bridged[0].reason.split()[-2]) == pytest.approx(GAP_S + 0.005, abs=0.006)
    after = [o for o in outputs if o.estimate.t_ns >= gap_end]
    assert all(o.state == TrackingState.TRACKING for o in after)
    assert after[0].tracks_in_graph > 0  # the tracks went on across the gap
    result = ate(trajectory_of(outputs), recording.groundtruth)
    print(f"bridged {GAP_S} s gap: ATE {result.rmse_m:.4f} m, clean {clean_ate:.4f} m")
    assert result.rmse_m <= clean_ate + 0.01
    assert all(np.all(np.isfinite(o.estimate.pose_cov)) for o in outputs)


def test_the_covariance_after_a_bridged_gap_covers_the_error(recording):
    """Pose NEES of the keyframes in the 2 s after the gap. They are correlated in time,
    so their mean is held to the 99 % point of a single χ²(6) value, not to the much
    narrower band of independent samples."""
    _, outputs, gap_end = run_with_gap(CFG, recording)
    published = [PublishedPose(o.estimate.t_ns, o.estimate.R_WB, o.estimate.p_WB,
                               pose_cov_gtsam_to_ros(o.estimate.pose_cov, o.estimate.R_WB))
                 for o in outputs]
    result = pose_nees(published, recording.groundtruth)
    after = (result.t_ns >= gap_end) & (result.t_ns < gap_end + 2_000_000_000)
    print(f"pose NEES in the 2 s after the gap: {result.pose[after].mean():.2f} "
          f"({after.sum()} keyframes), whole run {result.pose.mean():.2f}")
    assert after.sum() >= 5
    assert result.pose[after].mean() <= chi2_band(6, 1, confidence=0.98)[1]


def test_a_gap_longer_than_the_bridge_restarts_and_says_so(recording, clean_ate):
    estimator, outputs, _ = run_with_gap(CFG.with_values({"imu.max_bridge_s": 0.2}), recording)
    stats = estimator.stats
    assert (stats.imu_gaps, stats.imu_gap_restarts, stats.relocalized) == (1, 1, 0)
    said = [o for o in outputs if o.reason.startswith("recovering from an IMU gap of")]
    assert said and said[0].state == TrackingState.RECOVERING
    assert outputs[-1].state == TrackingState.TRACKING
    result = ate(trajectory_of(outputs), recording.groundtruth)
    allowed = 0.5 * CFG["imu.gap_acc_sigma"] * GAP_S**2  # the unknown motion's 1 σ
    print(f"restarted after a {GAP_S} s gap: ATE {result.rmse_m:.4f} m, clean {clean_ate:.4f} m")
    assert result.rmse_m <= clean_ate + allowed
