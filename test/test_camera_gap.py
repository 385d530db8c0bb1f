"""Images missing for over a second (a camera blackout, a stalled front-end): the keyframe
after the gap is predicted by the IMU alone, so it is solved to convergence before the
post-solve gate judges its observations, and the gap is counted."""
import gtsam
import numpy as np
import pytest

from vio_backend.core import estimator as estimator_module
from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.core.fixed_lag_backend import FixedLagBackend
from vio_backend.core.isam2_backend import Isam2Backend
from vio_backend.core.types import ImuSample, TrackingState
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
