"""Images missing for over a second (a camera blackout, a stalled front-end): the keyframe
after the gap is predicted by the IMU alone, so it is solved to convergence before the
post-solve gate judges its observations, and the gap is counted; the fixed lag's window
does not count it towards its lag."""
import gtsam
import numpy as np
import pytest

from vio_backend.core import estimator as estimator_module
from vio_backend.core import fixed_lag_backend
from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.core.fixed_lag_backend import FixedLagBackend
from vio_backend.core.isam2_backend import Isam2Backend
from vio_backend.core.types import ImuSample, TrackingState
from vio_backend.eval.metrics import ate
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import synthetic_recording
from vio_backend.sim.features import TrackParams

pytestmark = pytest.mark.slow

GAP_AT_S = 10.0


@pytest.fixture(scope="module")
def recording():
    return synthetic_recording(Config(), TrackParams(), seed=4, duration_s=14.0)


def run_without_images(cfg: Config, recording, gap_s: float):
    """A run whose images stop for ``gap_s`` from GAP_AT_S on (the IMU goes on)."""
    t0 = int(recording.imu_t_ns[0])
    lo, hi = t0 + int(GAP_AT_S * 1e9), t0 + int((GAP_AT_S + gap_s) * 1e9)
    estimator = Estimator(cfg)
    outputs = feed.run(estimator, recording,
                       skip=lambda e: not isinstance(e, ImuSample) and lo <= e.t_ns < hi)
    return estimator, outputs, hi


@pytest.mark.parametrize("backend", ["fixed_lag", "isam2"])
def test_the_keyframe_after_a_long_gap_is_solved_to_convergence(recording, monkeypatch,
                                                                backend):
    refined = []
    cls = FixedLagBackend if backend == "fixed_lag" else Isam2Backend
    original = cls.refine

    def spy(self, iterations):
        refined.append(iterations)
        return original(self, iterations)

    monkeypatch.setattr(cls, "refine", spy)
    cfg = Config({"backend": backend})
    estimator, outputs, gap_end = run_without_images(cfg, recording, 1.5)
    assert estimator.stats.camera_gaps == 1
    assert refined == [estimator_module.BRIDGE_ITERATIONS]
    assert estimator.stats.resets == 0 and estimator.stats.imu_gaps == 0
    after = [o for o in outputs if o.estimate.t_ns >= gap_end]
    assert after and all(o.state == TrackingState.TRACKING for o in after)
    assert after[0].tracks_in_graph > 0

    refined.clear()
    estimator, _, _ = run_without_images(cfg, recording, 0.5)
    assert estimator.stats.camera_gaps == 0 and refined == []


def test_one_more_step_after_the_gap_barely_moves_the_keyframe(recording, monkeypatch):
    """The converged solve: a further Gauss-Newton step moves the keyframe after the gap
    by well under a millimetre."""
    moved = []
    original = Estimator._finish

    def spy(self, k, t_ns, *args, **kwargs):
        if self.stats.camera_gaps == 1 and not moved:
            before = self._backend.estimate.atPose3(gtsam.symbol("x", k))
            self._backend.refine(1)
            after = self._backend.estimate.atPose3(gtsam.symbol("x", k))
            moved.append(float(np.linalg.norm(before.translation() - after.translation())))
        return original(self, k, t_ns, *args, **kwargs)

    monkeypatch.setattr(Estimator, "_finish", spy)
    run_without_images(Config(), recording, 1.5)
    print(f"a further step after the gap moved the keyframe by {1e3 * moved[0]:.3f} mm")
    assert moved and moved[0] < 2e-4


def test_a_blackout_longer_than_the_window_keeps_the_scale(monkeypatch):
    """A 3 s blackout, longer than the fixed lag's 2 s window: the window counts the time
    seen, so the keyframes before the gap stay until the new tracks have placed the ones
    after it. When the lag counted the clock, the keyframe before the gap left with the
    first one after it, the blackout's IMU factor was frozen into the prior at the IMU's
    prediction, and the new tracks took their scale from it (0.65 m ATE on this flight;
    0.022 m without the blackout)."""
    recording = synthetic_recording(Config(), TrackParams(), seed=1, duration_s=30.0)
    t0 = int(recording.imu_t_ns[0])
    lo, hi = t0 + 18 * 10**9, t0 + 21 * 10**9

    def blackout(event):
        return not isinstance(event, ImuSample) and lo <= event.t_ns < hi

    def run() -> float:
        estimator = Estimator(Config())
        outputs = feed.run(estimator, recording, skip=blackout)
        assert estimator.stats.camera_gaps == 1 and estimator.stats.resets == 0
        assert estimator.state == TrackingState.TRACKING
        return ate(trajectory_of(outputs), recording.groundtruth).rmse_m

    seen = run()
    print(f"ATE with a 3 s blackout: {seen:.4f} m")
    assert seen < 0.05
    monkeypatch.setattr(fixed_lag_backend, "BLIND_INTERVAL_NS", np.inf)  # the clock's lag
    assert run() > 0.2
