"""Stereo tracks in the graph: the rig factor against hand-built projection factors, the
extrinsic convention of each camera, and tracks that join on the keyframe they are
first seen in because the baseline is inside one keyframe."""
import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.core.smart_factors import SmartFactorBuilder
from vio_backend.core.tracks import Track
from vio_backend.core.types import FeatureFrame, ImuSample

STEREO = Config({"cameras.count": 2})
MONO = Config()
POINT = np.array([0.3, 0.4, 4.0])


def _poses(n, step=0.15):
    return [gtsam.Pose3(gtsam.Rot3.Ypr(0.02 * i, 0.01, -0.01 * i),
                        np.array([0.02 * i, step * i, 0.01 * i])) for i in range(n)]


def _values(poses):
    values = gtsam.Values()
    for i, pose in enumerate(poses):
        values.insert(X(i), pose)
    return values


def _observe(builder, pose, point, cam):
    """Ideal-pinhole pixel (cam0's calibration) and normalized coordinates of ``point``
    seen by camera ``cam`` of the rig at body pose ``pose``."""
    R_WC, p_WC = builder.camera_poses([pose], cam)
    p_C = R_WC[0].T @ (point - p_WC[0])
    xy = p_C[:2] / p_C[2]
    return xy, builder.pixels(xy[None])[0]


def _stereo_track(builder, poses, point, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    track = Track(7)
    for kf, pose in enumerate(poses):
        for cam in (0, 1):
            xy, uv = _observe(builder, pose, point, cam)
            track.add(kf, xy, uv + rng.normal(0.0, noise, 2), cam)
    return track


def test_one_camera_rig_factor_is_the_mono_smart_factor():
    builder = SmartFactorBuilder(MONO)
    poses = _poses(4)
    rng = np.random.default_rng(3)
    track = Track(1)
    for kf, pose in enumerate(poses):
        xy, uv = _observe(builder, pose, POINT, 0)
        track.add(kf, xy, uv + rng.normal(0.0, 0.7, 2))
    rig = builder.build(track)
    mono = gtsam.SmartProjectionPoseFactorCal3_S2(builder.noise, builder.K,
                                                  builder.body_P_cams[0], builder.params)
    for kf, uv in zip(track.keyframes, track.uv):
        mono.add(uv, X(kf))
    values = _values(poses)
    assert rig.error(values) == pytest.approx(mono.error(values), rel=1e-12)
    assert rig.error(values) > 0.1
    np.testing.assert_allclose(rig.linearize(values).augmentedInformation(),
                               mono.linearize(values).augmentedInformation(), rtol=1e-10,
                               atol=1e-9)


def test_each_camera_uses_its_own_extrinsic():
    """Noise-free observations through cam1's T_BC fit exactly; read as cam0's they do
    not (the body_P_sensor convention of the rig: camera pose = body pose * T_BC)."""
    builder = SmartFactorBuilder(STEREO)
    poses = _poses(3)
    values = _values(poses)
    for pose in poses:
        camera = gtsam.PinholeCameraCal3_S2(pose.compose(gtsam.Pose3(STEREO.camera_T_BC(1))),
                                            builder.K)
        np.testing.assert_allclose(camera.project(POINT),
                                   _observe(builder, pose, POINT, 1)[1], atol=1e-9)
    track = Track(1)
    for kf, pose in enumerate(poses):
        xy, uv = _observe(builder, pose, POINT, 1)
        track.add(kf, xy, uv, 1)
    assert builder.build(track).error(values) < 1e-12
    # one keyframe's pair places the point; with the cameras swapped it lands elsewhere
    pair = _stereo_track(builder, poses[:1], POINT)
    found = builder.build(pair).point(_values(poses[:1]))
    np.testing.assert_allclose(found.get(), POINT, atol=1e-6)
    pair.cams = [1, 0]
    swapped = builder.build(pair).point(_values(poses[:1]))
    assert not swapped.valid() or np.linalg.norm(swapped.get() - POINT) > 1.0


def test_rig_factor_matches_a_hand_built_pair_of_projection_factors():
    """Error at the triangulated point, and the Hessian on the poses: the Schur
    complement of explicit projection factors (one per camera and keyframe) with the
    point eliminated."""
    builder = SmartFactorBuilder(STEREO)
    poses = _poses(3)
    values = _values(poses)
    track = _stereo_track(builder, poses, POINT, noise=0.8, seed=1)
    factor = builder.build(track)
    assert list(factor.cameraIds()) == [0, 1, 0, 1, 0, 1]
    assert len(factor.keys()) == 3
    point = factor.point(values).get()
    landmark = gtsam.symbol("l", 7)
    graph = gtsam.NonlinearFactorGraph()
    for i in range(len(track)):
        graph.add(builder.projection(track, i, landmark))
    explicit = _values(poses)
    explicit.insert(landmark, gtsam.Point3(*point))
    assert factor.error(values) == pytest.approx(graph.error(explicit), rel=1e-9)
    assert factor.error(values) > 0.1

    keys = [X(i) for i in range(len(poses))]
    linear = graph.linearize(explicit)
    _, marginal = linear.eliminatePartialSequential(gtsam.Ordering([landmark]))
    ordering = gtsam.Ordering(keys)
    schur = marginal.augmentedHessian(ordering)
    smart = gtsam.GaussianFactorGraph()
    smart.push_back(factor.linearize(values))
    ours = smart.augmentedHessian(ordering)
    scale = np.abs(schur).max()
    np.testing.assert_allclose(ours[:-1, :-1], schur[:-1, :-1], atol=1e-6 * scale)
    np.testing.assert_allclose(ours[:-1, -1], schur[:-1, -1], atol=1e-6 * scale)


def test_a_stereo_pair_triangulates_from_one_keyframe():
    builder = SmartFactorBuilder(STEREO)
    pose = _poses(1)
    track = _stereo_track(builder, pose, POINT)
    assert track.is_stereo()
    found = builder.reprojection(track, _values(pose))
    assert found.status == "valid"
    np.testing.assert_allclose(found.point_W, POINT, atol=1e-6)
    # the baseline (11 cm) seen from 4 m
    assert found.parallax_deg == pytest.approx(np.degrees(0.110 / 4.0), rel=0.1)


def test_keep_newest_counts_keyframes_and_keeps_a_pair_whole():
    builder = SmartFactorBuilder(STEREO)
    track = _stereo_track(builder, _poses(5), POINT)
    track.keep_newest(5)  # 10 observations of 5 keyframes: nothing to drop
    assert len(track) == 10
    track.keep_newest(3)
    assert track.keyframes == [2, 2, 3, 3, 4, 4]
    assert track.cams == [0, 1, 0, 1, 0, 1]


# --- through the estimator, at rest ---------------------------------------------------

G = 9.81
R_WB = gtsam.Rot3.Ypr(0.3, -1.5, 0.05)  # EuRoC-like: body x up, the camera level
P_WB = np.array([1.0, 2.0, 1.0])


def _rest_inputs(cfg, seconds, new_ids_at_s, rng):
    """IMU at rest and feature frames of a static rig: 40 points seen from t = 0, and 20
    more whose tracks start at ``new_ids_at_s``; both cameras when the rig has two."""
    builder = SmartFactorBuilder(cfg)
    pose = gtsam.Pose3(R_WB, P_WB)
    R_WC, p_WC = builder.camera_poses([pose], 0)
    rays = np.c_[rng.uniform(-0.5, 0.5, (60, 2)), np.ones(60)]
    points = p_WC[0] + (rays * rng.uniform(2.0, 5.0, (60, 1))) @ R_WC[0].T
    acc = R_WB.matrix().T @ np.array([0.0, 0.0, G])
    imu = [ImuSample(int(t * 1e9), acc, np.zeros(3)) for t in np.arange(0.0, seconds, 0.005)]
    frames = []
    for t in np.arange(0.05, seconds - 0.2, 0.05):
        ids, xy, cams = [], [], []
        for j, point in enumerate(points):
            if j >= 40 and t < new_ids_at_s:
                continue
            for cam in range(cfg["cameras.count"]):
                ids.append(j)
                xy.append(_observe(builder, pose, point, cam)[0])
                cams.append(cam)
        frames.append(FeatureFrame(int(t * 1e9), np.array(ids), np.array(xy), np.array(cams)))
    return imu, frames


def _run(cfg, seconds=4.0, new_ids_at_s=3.0):
    """Outputs, and after each the (in graph, keyframes seen) of the late tracks."""
    imu, frames = _rest_inputs(cfg, seconds, new_ids_at_s, np.random.default_rng(5))
    estimator = Estimator(cfg)
    outputs, late, frames = [], [], list(frames)
    for sample in imu:
        while frames and frames[0].t_ns <= sample.t_ns - 60_000_000:
            new = estimator.add_features(frames.pop(0)) + estimator.add_imu(sample)
            for output in new:
                tracks = estimator.vision.tracks.tracks
                late.append({j: (tracks[j].in_graph, len(set(tracks[j].keyframes)))
                             for j in range(40, 60) if j in tracks})
            outputs += new
        outputs += estimator.add_imu(sample)
    return outputs, late


def test_at_rest_stereo_tracks_join_on_the_keyframe_they_are_first_seen_in():
    outputs, late = _run(STEREO)
    assert len(outputs) > 5, "the estimator never started"
    assert outputs[1].tracks_in_graph >= 35  # the tracks seen since the start
    first_seen = next(i for i, seen in enumerate(late) if seen)
    joined = [j for j, (in_graph, kfs) in late[first_seen].items() if in_graph and kfs == 1]
    assert len(joined) >= 15
    assert outputs[first_seen].tracks_in_graph >= 50
    # a static rig stays where it started
    assert np.linalg.norm(outputs[-1].estimate.p_WB - outputs[0].estimate.p_WB) < 0.01


def test_at_rest_mono_tracks_never_join():
    outputs, _ = _run(MONO)
    assert len(outputs) > 5
    assert max(o.tracks_in_graph for o in outputs) == 0


@pytest.mark.parametrize("mode", ["JACOBIAN_Q", "JACOBIAN_SVD"])
def test_jacobian_linearization_keeps_the_mono_smart_factor(mode):
    """The rig factor linearizes to a Hessian only; with one camera the Jacobian modes
    still work, with the mono smart factor, and grow in place."""
    builder = SmartFactorBuilder(Config({"tracks.linearization": mode}))
    poses = _poses(4)
    track = Track(1)
    for kf, pose in enumerate(poses[:3]):
        xy, uv = _observe(builder, pose, POINT, 0)
        track.add(kf, xy, uv)
    factor = builder.build(track)
    assert isinstance(factor, gtsam.SmartProjectionPoseFactorCal3_S2)
    xy, uv = _observe(builder, poses[3], POINT, 0)
    builder.grow(factor, [uv + 0.5], [3], [0])
    assert len(factor.keys()) == 4
    assert factor.error(_values(poses)) > 0.01
    assert factor.linearize(_values(poses)) is not None


def test_two_tracks_of_one_id_get_landmarks_of_their_own():
    """A track id can come back (a duplicate on one spot ends a track whose id the
    front-end still reports) while the old track's landmark is in the window: the new
    track's landmark must not take the old one's key."""
    from vio_backend.core.track_factors import TrackFactors
    from vio_backend.core.types import EstimatorStats

    vision = TrackFactors(STEREO, EstimatorStats())
    builder = vision.smart
    values, stamps = gtsam.Values(), {}
    keys = []
    for _ in range(2):
        track = _stereo_track(builder, _poses(2), POINT)
        track.point_W = POINT
        vision._to_landmark(track, gtsam.NonlinearFactorGraph(), values, stamps, 1.0)
        keys.append(track.landmark)
    assert keys[0] != keys[1] and values.size() == 2
