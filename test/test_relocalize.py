"""PnP relocalization: the body pose from triangulated points, starting a metre off."""
import gtsam
import numpy as np
import pytest

from vio_backend.core.config import Config
from vio_backend.core.relocalize import MIN_INLIERS, locate

CFG = Config()
T_BC = CFG.T_BC
FX = CFG["camera.intrinsics"][0]
THRESHOLD = 4.0 / FX  # 4 px in normalized units


def _scene(rng, n, pose_WB, outliers=0):
    """Points 2-8 m in front of the camera of ``pose_WB``, their normalized projections
    with 1 px noise, ``outliers`` of them replaced by random image points."""
    T_WC = pose_WB.matrix() @ T_BC
    p_C = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(2, 8, n)]
    points_W = p_C @ T_WC[:3, :3].T + T_WC[:3, 3]
    xy = p_C[:, :2] / p_C[:, 2:] + rng.normal(0, 1.0 / FX, (n, 2))
    xy[:outliers] = rng.uniform(-0.5, 0.5, (outliers, 2))
    return points_W, xy


TRUE = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, -0.1, 0.05), np.array([1.0, -2.0, 0.5]))
GUESS = gtsam.Pose3(TRUE.rotation().compose(gtsam.Rot3.Rodrigues(0.1, -0.1, 0.05)),
                    TRUE.translation() + np.array([0.8, -0.5, 0.3]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_the_pose_from_a_metre_off_with_outliers(seed):
    points_W, xy = _scene(np.random.default_rng(seed), 60, TRUE, outliers=10)
    found = locate(points_W, xy, T_BC, GUESS, THRESHOLD)
    assert found is not None
    pose, inliers = found
    assert 45 <= inliers <= 50
    assert np.linalg.norm(pose.translation() - TRUE.translation()) < 0.03
    assert np.linalg.norm(gtsam.Rot3.Logmap(pose.rotation().between(TRUE.rotation()))) < 0.005


def test_too_few_points_or_no_agreement_give_none():
    rng = np.random.default_rng(3)
    points_W, xy = _scene(rng, MIN_INLIERS - 1, TRUE)
    assert locate(points_W, xy, T_BC, GUESS, THRESHOLD) is None
    points_W, _ = _scene(rng, 40, TRUE)
    noise = rng.uniform(-0.5, 0.5, (40, 2))  # images that match no pose
    assert locate(points_W, noise, T_BC, GUESS, THRESHOLD) is None
