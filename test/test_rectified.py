"""One stereo factor per landmark and keyframe: the rig made rectified by rotating each
camera's rays, against the pair of projection factors it replaces; and the bookkeeping of
landmark tracks whose keyframes hold such a factor."""
import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from vio_backend.core.config import Config
from vio_backend.core.rectified import RECTIFIED_MAX_DEG, rectify
from vio_backend.core.smart_factors import SmartFactorBuilder
from vio_backend.core.track_factors import TrackFactors
from vio_backend.core.tracks import Track
from vio_backend.core.types import EstimatorStats

STEREO = Config({"cameras.count": 2})
LANDMARK = gtsam.symbol("l", 0)
POINTS = np.array([[0.3, 0.4, 4.0], [-1.5, 0.9, 3.0], [2.0, -1.2, 6.0], [0.0, 0.0, 12.0]])


def _observe(builder, pose, point, cam):
    R_WC, p_WC = builder.camera_poses([pose], cam)
    p_C = R_WC[0].T @ (point - p_WC[0])
    xy = p_C[:2] / p_C[2]
    return xy, builder.pixels(xy[None])[0]


def _pose(i=0):
    return gtsam.Pose3(gtsam.Rot3.Ypr(0.03 * i, 0.02, -0.01 * i), np.array([0.1 * i, 0.05, 0.0]))


def _track(builder, poses, point, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    track = Track(3)
    for kf, pose in enumerate(poses):
        for cam in (0, 1):
            xy, uv = _observe(builder, pose, point, cam)
            xy = xy + rng.normal(0.0, noise, 2) / builder.K_mat[0, 0]
            track.add(kf, xy, builder.pixels(xy[None])[0], cam)
    return track


def _values(poses, point):
    values = gtsam.Values()
    for i, pose in enumerate(poses):
        values.insert(X(i), pose)
    values.insert(LANDMARK, gtsam.Point3(*point))
    return values


def _pair_and_stereo(builder, track, kf=0):
    i0 = track.views().index((kf, 0))
    pair = gtsam.NonlinearFactorGraph()
    pair.add(builder.projection(track, i0, LANDMARK))
    pair.add(builder.projection(track, i0 + 1, LANDMARK))
    stereo = gtsam.NonlinearFactorGraph()
    stereo.add(builder.rectified.factor(track.xy[i0], track.xy[i0 + 1], X(kf), LANDMARK))
    return pair, stereo


def test_euroc_rig_is_rectified_by_small_rotations():
    builder = SmartFactorBuilder(STEREO)
    rectified = builder.rectified
    assert rectified is not None
    T_BC0, T_BC1 = np.array(STEREO.rig_T_BC)
    b = np.linalg.norm((np.linalg.inv(T_BC0) @ T_BC1)[:3, 3])
    assert rectified.K.baseline() == pytest.approx(b, rel=1e-12)
    # the right rectified camera is the left one moved by the baseline along its x axis
    T_BR = rectified.body_P_rectified.matrix()
    right_in_left = np.linalg.inv(T_BR) @ T_BC1
    np.testing.assert_allclose(right_in_left[:3, 3], [b, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(rectified.R_RC1 @ T_BC1[:3, :3].T @ T_BR[:3, :3], np.eye(3),
                               atol=1e-12)
    # EuRoC's cameras are 0.8 deg apart; each is turned by about half that
    for R in (rectified.R_RC0, rectified.R_RC1):
        angle = np.degrees(np.arccos((np.trace(R) - 1.0) / 2.0))
        assert 0.1 < angle < 1.0


def test_noise_free_pair_fits_the_stereo_factor_exactly():
    """Rays rotate exactly: a point seen by both cameras lands on one row of the rectified
    pair, and the stereo factor's error at the point is zero, at any place in the image."""
    builder = SmartFactorBuilder(STEREO)
    pose = _pose(2)
    for point_C in POINTS:
        point = pose.transformFrom(gtsam.Pose3(STEREO.camera_T_BC(0)).transformFrom(point_C))
        xy0, _ = _observe(builder, pose, point, 0)
        xy1, _ = _observe(builder, pose, point, 1)
        measured = builder.rectified.measurement(xy0, xy1)
        # the row of each camera, from its rotated ray, through the ideal pinhole
        rows = [(R @ np.append(xy, 1.0))[1] / (R @ np.append(xy, 1.0))[2] * STEREO.K[1, 1]
                + STEREO.K[1, 2] for R, xy in ((builder.rectified.R_RC0, xy0),
                                               (builder.rectified.R_RC1, xy1))]
        assert rows[0] == pytest.approx(rows[1], abs=1e-9)
        assert measured.v() == pytest.approx(rows[0], abs=1e-9)
        factor = builder.rectified.factor(xy0, xy1, X(0), LANDMARK)
        values = gtsam.Values()
        values.insert(X(0), pose)
        values.insert(LANDMARK, gtsam.Point3(*point))
        assert factor.error(values) < 1e-16


def test_stereo_factor_carries_the_information_of_the_pair():
    """The Hessian on pose and point of the stereo factor is that of the two projection
    factors it replaces (to the noise mapping of a sub-degree rotation), and its error
    differs from theirs by a constant (the epipolar part vL - vR, which no state moves)."""
    builder = SmartFactorBuilder(STEREO)
    poses = [_pose(1)]
    for j, point_C in enumerate(POINTS):
        point = poses[0].transformFrom(gtsam.Pose3(STEREO.camera_T_BC(0)).transformFrom(point_C))
        track = _track(builder, poses, point, noise=0.8, seed=j)
        pair, stereo = _pair_and_stereo(builder, track)
        values = _values(poses, point)
        ordering = gtsam.Ordering([X(0), LANDMARK])
        H_pair = pair.linearize(values).hessian(ordering)[0]
        H_stereo = stereo.linearize(values).hessian(ordering)[0]
        scale = np.abs(H_pair).max()
        np.testing.assert_allclose(H_stereo, H_pair, atol=0.03 * scale)
        offset = pair.error(values) - stereo.error(values)
        assert offset >= -1e-12
        moves = [(np.array([0.0, 0.0, 0.0, 0.05, 0.0, 0.0]), np.zeros(3)),
                 (np.array([0.0, 0.01, 0.0, 0.0, 0.0, 0.0]), np.zeros(3)),
                 (np.zeros(6), np.array([0.0, 0.1, 0.0])),
                 (np.array([0.005, -0.004, 0.006, 0.02, -0.03, 0.04]), np.array([0.05, 0.0, -0.1]))]
        for pose_step, point_step in moves:
            moved = gtsam.Values()
            moved.insert(X(0), poses[0].retract(pose_step))
            moved.insert(LANDMARK, gtsam.Point3(*(point + point_step)))
            assert abs(pair.error(moved) - pair.error(values)) > 0.5  # a move that shows
            assert pair.error(moved) - stereo.error(moved) == pytest.approx(
                offset, abs=0.02 * pair.error(moved) + 1e-6)


def test_stereo_factor_jacobian_matches_numerical_differentiation():
    builder = SmartFactorBuilder(STEREO)
    pose = _pose(3)
    point = pose.transformFrom(gtsam.Pose3(STEREO.camera_T_BC(0)).transformFrom(POINTS[1]))
    track = _track(builder, [pose], point, noise=0.5, seed=4)
    factor = builder.rectified.factor(track.xy[0], track.xy[1], X(0), LANDMARK)
    values = _values([pose], point)
    A = factor.linearize(values).jacobian()[0]  # whitened: [pose 6 | point 3]
    r0 = factor.whitenedError(values)
    eps = 1e-6
    numeric = np.zeros((3, 9))
    for d in range(9):
        step = np.zeros(9)
        step[d] = eps
        moved = gtsam.Values()
        moved.insert(X(0), pose.retract(step[:6]))
        moved.insert(LANDMARK, gtsam.Point3(*(point + step[6:])))
        numeric[:, d] = (factor.whitenedError(moved) - r0) / eps
    np.testing.assert_allclose(A, numeric, atol=1e-3 * np.abs(A).max())


@pytest.mark.parametrize("case", ["vertical", "verged"])
def test_rigs_far_from_rectified_keep_projection_factors(case):
    T_BC0 = np.eye(4)
    T_BC1 = np.eye(4)
    if case == "vertical":
        T_BC1[:3, 3] = [0.0, 0.12, 0.0]
    else:
        T_BC1[:3, 3] = [0.12, 0.0, 0.0]
        T_BC1[:3, :3] = gtsam.Rot3.Yaw(np.radians(2.5 * RECTIFIED_MAX_DEG)).matrix()
    assert rectify(T_BC0, T_BC1, STEREO.K, 1.0) is None
    T_BC1[:3, :3] = gtsam.Rot3.Yaw(np.radians(0.5 * RECTIFIED_MAX_DEG)).matrix()
    T_BC1[:3, 3] = [0.12, 0.0, 0.0]
    assert rectify(T_BC0, T_BC1, STEREO.K, 1.0) is not None


def test_a_landmark_track_gets_one_factor_per_stereo_keyframe():
    """Pairs become stereo factors, a keyframe seen by one camera a projection factor;
    both views of a pair name the factor's slot."""
    vision = TrackFactors(STEREO, EstimatorStats())
    builder = vision.smart
    poses = [_pose(i) for i in range(3)]
    track = _track(builder, poses, POINTS[0])
    del track.keyframes[3], track.xy[3], track.uv[3], track.cams[3]  # keyframe 1: cam0 only
    track.point_W = POINTS[0]
    factors, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
    added = vision._to_landmark(track, factors, values, stamps, 1.0)
    assert [type(factors.at(i)).__name__ for i in range(factors.size())] == [
        "GenericStereoFactor3D", "GenericProjectionFactorCal3_S2", "GenericStereoFactor3D"]
    assert [views for _, views in added] == [((0, 0), (0, 1)), ((1, 0),), ((2, 0), (2, 1))]
    vision.record_slots(added, [10, 11, 12])
    assert track.obs_slots == {(0, 0): 10, (0, 1): 10, (1, 0): 11, (2, 0): 12, (2, 1): 12}


def test_gate_refusing_one_camera_keeps_the_other_as_a_projection_factor():
    """The post-solve gate refuses cam1's observation at keyframe 1 of a landmark track:
    the pair's stereo factor goes, and the next update gives cam0's observation a
    projection factor of its own, with its own slot."""
    vision = TrackFactors(STEREO, EstimatorStats())
    builder = vision.smart
    poses = [_pose(i) for i in range(3)]
    track = _track(builder, poses, POINTS[0], noise=0.3, seed=2)
    track.uv[3] = track.uv[3] + np.array([40.0, -25.0])  # cam1 at keyframe 1: an outlier
    track.point_W = POINTS[0]
    factors, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
    added = vision._to_landmark(track, factors, values, stamps, 1.0)
    vision.record_slots(added, [20, 21, 22])
    estimate = gtsam.Values()
    for i, pose in enumerate(poses):
        estimate.insert(X(i), pose)
    estimate.insert(track.landmark, gtsam.Point3(*POINTS[0]))
    vision._gate_landmarks([track], estimate, STEREO["tracks.outlier_gate_sigma"])
    assert vision.remove_next == [21]
    assert track.views() == [(0, 0), (0, 1), (1, 0), (2, 0), (2, 1)]
    assert track.obs_slots == {(0, 0): 20, (0, 1): 20, (2, 0): 22, (2, 1): 22}
    readded = gtsam.NonlinearFactorGraph()
    again = vision._readd(readded, {0, 1, 2})
    assert readded.size() == 1 and again == [(track, ((1, 0),))]
    factor = readded.at(0)
    assert isinstance(factor, gtsam.GenericProjectionFactorCal3_S2)
    np.testing.assert_allclose(factor.measured(), track.uv[2])
    assert vision.readd_next == []
    vision.record_slots(again, [30])
    assert track.obs_slots[(1, 0)] == 30
