"""Smart projection factors on the installed wheel: thresholds in force, no silent
degeneracy, and the replace-by-slot protocol inside iSAM2."""
import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from vio_backend.core.config import Config
from vio_backend.core.isam2_backend import Isam2Backend
from vio_backend.core.smart_factors import SmartFactorBuilder, triangulation_angle_deg
from vio_backend.core.tracks import Track

CFG = Config()


def _poses(n=4, baseline=0.15):
    """Body poses moving sideways (body y), the camera (EuRoC T_BC) looking along body z."""
    return [gtsam.Pose3(gtsam.Rot3(), np.array([0.0, baseline * i, 0.0])) for i in range(n)]


def _track(builder, poses, point_W, offsets=None):
    track = Track(1)
    R_WC, p_WC = builder.camera_poses(poses)
    for i in range(len(poses)):
        p_C = R_WC[i].T @ (point_W - p_WC[i])
        xy = p_C[:2] / p_C[2]
        uv = builder.pixels(xy[None])[0]
        if offsets is not None:
            uv = uv + offsets[i]
            xy = np.linalg.solve(CFG.K[:2, :2], uv - CFG.K[:2, 2])
        track.add(i, xy, uv)
    return track


def _values(poses):
    values = gtsam.Values()
    for i, pose in enumerate(poses):
        values.insert(X(i), pose)
    return values


POINT = np.array([0.3, 0.4, 5.0])


def test_dynamic_outlier_threshold_is_a_float_in_force():
    poses = _poses(3)
    offsets = [np.zeros(2), np.zeros(2), np.array([20.0, 0.0])]
    for threshold, status in [(5.0, "outlier"), (2.5, "outlier"), (100.0, "valid")]:
        builder = SmartFactorBuilder(CFG.with_values(
            {"tracks.dynamic_outlier_rejection_px": threshold}))
        track = _track(builder, poses, POINT, offsets)
        assert builder.reprojection(track, _values(poses)).status == status
        error = builder.build(track).error(_values(poses))
        assert (error > 1.0) == (status == "valid")


def test_landmark_distance_threshold_is_a_float_in_force():
    poses = _poses(3)
    distance = np.linalg.norm(POINT - np.array([0.0, 0.15, 0.0]))
    for threshold, status in [(distance - 0.5, "far point"), (distance + 0.5, "valid")]:
        builder = SmartFactorBuilder(CFG.with_values(
            {"tracks.landmark_distance_threshold_m": threshold}))
        track = _track(builder, poses, POINT)
        assert builder.reprojection(track, _values(poses)).status == status


def test_pixel_calibration_makes_vision_constrain_the_pose():
    """A perturbed pose gives a large error; with a unit calibration and normalized
    measurements (the trap) the default rank tolerance makes the same track degenerate."""
    poses = _poses(4)
    builder = SmartFactorBuilder(CFG)
    track = _track(builder, poses, POINT)
    perturbed = list(poses)
    perturbed[3] = poses[3].retract(np.array([0.0, 0.0, 0.0, 0.05, 0.0, 0.0]))
    assert builder.build(track).error(_values(perturbed)) > 1.0

    unit = gtsam.SmartProjectionPoseFactorCal3_S2(
        gtsam.noiseModel.Isotropic.Sigma(2, 1.0 / 458.0), gtsam.Cal3_S2(1, 1, 0, 0, 0),
        builder.body_P_cams[0], builder.params)
    for kf, xy in zip(track.keyframes, track.xy):
        unit.add(np.asarray(xy), X(kf))
    assert unit.point(_values(perturbed)).degenerate()
    assert unit.error(_values(perturbed)) == 0.0


def test_whitened_errors_match_gtsam_camera_projection():
    builder = SmartFactorBuilder(CFG)
    poses = [gtsam.Pose3(gtsam.Rot3.Ypr(0.1 * i, -0.05, 0.02 * i), np.array([0.1, 0.2 * i, 0.0]))
             for i in range(3)]
    uv = np.array([[300.0, 200.0], [310.0, 190.0], [290.0, 250.0]])
    R_WC, p_WC = builder.camera_poses(poses)
    ours = builder.whitened_errors(POINT, R_WC, p_WC, uv)
    for i, pose in enumerate(poses):
        camera = gtsam.PinholeCameraCal3_S2(pose.compose(builder.body_P_cams[0]), builder.K)
        ref = np.linalg.norm(camera.project(POINT) - uv[i]) / CFG["camera.pixel_sigma"]
        assert ours[i] == pytest.approx(ref, rel=1e-9)


def test_parallax_is_the_triangulation_angle():
    builder = SmartFactorBuilder(CFG)
    # rotation about the camera centre: no baseline, so no triangulation (and no parallax)
    # although the pixels move
    t_BC = CFG.T_BC[:3, 3]
    rotating = [gtsam.Pose3(gtsam.Rot3.Rz(0.1 * i), -gtsam.Rot3.Rz(0.1 * i).matrix() @ t_BC)
                for i in range(3)]
    track = _track(builder, rotating, POINT)
    assert builder.reprojection(track, _values(rotating)).point_W is None
    # translation by 0.3 m at 5 m depth: about 3.4 deg
    moving = _poses(3)
    rep = builder.reprojection(_track(builder, moving, POINT), _values(moving))
    assert rep.parallax_deg == pytest.approx(np.degrees(np.arctan2(0.3, 5.0)), abs=0.2)
    _, centers = builder.camera_poses(moving)
    assert triangulation_angle_deg(POINT, centers) == pytest.approx(rep.parallax_deg, abs=1e-6)


@pytest.mark.parametrize("reuse", [True, False])
def test_isam2_replaces_factors_by_slot(reuse):
    """A grown factor goes in as new while the old slot is removed; with
    findUnusedFactorSlots the freed slot is reused by a later update."""
    backend = Isam2Backend(CFG.with_values({"isam2.find_unused_factor_slots": reuse}))
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), noise))
    graph.add(gtsam.BetweenFactorPose3(X(0), X(1), gtsam.Pose3(), noise))
    values.insert(X(0), gtsam.Pose3())
    values.insert(X(1), gtsam.Pose3())
    assert backend.update(graph, values, {}, []) == [0, 1]
    target = gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0.0, 0.0]))
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.BetweenFactorPose3(X(0), X(1), target, noise))
    assert backend.update(graph, gtsam.Values(), {}, [1]) == [2]  # slot 1 freed now
    assert np.allclose(backend.estimate.atPose3(X(1)).translation(), [1.0, 0.0, 0.0], atol=1e-6)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(1), target, noise))
    slots = backend.update(graph, gtsam.Values(), {}, [])
    assert slots == ([1] if reuse else [3])
    assert backend.num_factors() == (3 if reuse else 4)


def test_degenerate_track_in_the_graph_does_not_make_the_system_indeterminate():
    """A track seen from one camera centre (no baseline) is degenerate; with
    ZERO_ON_DEGENERACY it contributes nothing and the poses held by priors still solve."""
    builder = SmartFactorBuilder(CFG)
    t_BC = CFG.T_BC[:3, 3]
    poses = [gtsam.Pose3(gtsam.Rot3.Rz(0.05 * i), -gtsam.Rot3.Rz(0.05 * i).matrix() @ t_BC)
             for i in range(3)]
    track = _track(builder, poses, POINT)
    backend = Isam2Backend(CFG)
    graph = gtsam.NonlinearFactorGraph()
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 0.01)
    for i, pose in enumerate(poses):
        graph.add(gtsam.PriorFactorPose3(X(i), pose, noise))
    graph.add(builder.build(track))
    backend.update(graph, _values(poses), {}, [])
    assert builder.build(track).error(_values(poses)) == 0.0
    for i, pose in enumerate(poses):
        assert backend.estimate.atPose3(X(i)).equals(pose, 1e-6)


def test_reprojection_singles_out_a_wrong_observation():
    builder = SmartFactorBuilder(CFG)
    poses = _poses(5)
    offsets = [np.zeros(2)] * 5
    offsets[3] = np.array([0.0, 9.0])  # 9 px off: an outlier at 1 px noise
    rep = builder.reprojection(_track(builder, poses, POINT, offsets), _values(poses))
    assert rep.status == "valid"
    assert int(np.argmax(rep.whitened)) == 3
    assert rep.whitened[3] > CFG["tracks.outlier_gate_sigma"]
    assert np.delete(rep.whitened, 3).max() < rep.whitened[3] / 2


def _gross(index, px=40.0, n=6):
    offsets = [np.zeros(2)] * n
    offsets[index] = np.array([px, -px])
    return offsets


def test_a_gross_outlier_silences_the_factor_and_leaving_it_out_names_it():
    """Past the rejection threshold the smart factor is inactive (zero error whatever the
    poses), and the worst error at the dragged point need not be the wrong observation's:
    triangulating without each observation in turn finds it."""
    builder = SmartFactorBuilder(CFG)
    poses = _poses(6)
    gate = CFG["tracks.outlier_gate_sigma"]
    for index in range(6):
        track = _track(builder, poses, POINT, _gross(index))
        assert builder.reprojection(track, _values(poses)).status == "outlier"
        moved = _values(poses[:-1] + [poses[-1].compose(gtsam.Pose3(gtsam.Rot3(), [0.3, 0, 0]))])
        assert builder.build(track).error(moved) == 0.0
        cameras = builder.cameras(_values(poses), track.keyframes)
        assert list(builder.culprits([track], cameras, gate)) == [index]


def _switched(builder, poses, at=3):
    """A track that reports POINT until ``at``, then another point (a tracker that slid)."""
    first = _track(builder, poses, POINT)
    second = _track(builder, poses, POINT + np.array([0.5, -0.4, 1.0]))
    track = Track(1)
    for i in range(len(poses)):
        source = first if i < at else second
        track.add(i, source.xy[i], source.uv[i])
    return track


def test_two_points_under_one_id_have_no_single_culprit():
    builder = SmartFactorBuilder(CFG)
    poses = _poses(6)
    switched = _switched(builder, poses)
    assert builder.reprojection(switched, _values(poses)).status == "outlier"
    short = _track(builder, poses[:2], POINT, [np.zeros(2), np.array([30.0, 0.0])])
    cameras = builder.cameras(_values(poses), range(6))
    assert list(builder.culprits([switched, short], cameras,
                                 CFG["tracks.outlier_gate_sigma"])) == [-1, -1]


class _Solved:
    """A backend stand-in: the gate reads only the estimate."""

    def __init__(self, values):
        self.estimate = values


@pytest.mark.parametrize("kind", ["outlier", "switch"])
def test_the_post_solve_gate_repairs_a_silenced_track(kind):
    """A track in the graph whose factor went inactive loses the observation that explains
    it; one that no observation explains is cut to its newest observation, and its
    factor leaves at the next update."""
    from vio_backend.core.track_factors import TrackFactors
    from vio_backend.core.types import EstimatorStats

    stats = EstimatorStats()
    factors = TrackFactors(CFG, stats)
    builder = factors.smart
    poses = _poses(6)
    track = (_track(builder, poses, POINT, _gross(2)) if kind == "outlier"
             else _switched(builder, poses))
    track.in_graph, track.slot, track.dirty = True, 7, False
    factors.tracks.tracks[track.track_id] = track
    factors.gate_solved(_Solved(_values(poses)), [track])
    if kind == "outlier":
        assert track.keyframes == [0, 1, 3, 4, 5]
        assert (stats.outliers_rejected, stats.tracks_cut) == (1, 0)
        assert track.in_graph and track.dirty  # rebuilt without it at the next update
        assert builder.reprojection(track, _values(poses)).status == "valid"
    else:
        assert track.keyframes == [5]
        assert (stats.outliers_rejected, stats.tracks_cut) == (0, 1)
        assert not track.in_graph and factors.remove_next == [7]


@pytest.mark.parametrize("slid_first, with_pose", [(True, True), (False, True),
                                                   (True, False), (False, False)])
def test_two_tracks_on_one_spot_feed_one_factor(slid_first, with_pose):
    """A tracker that slid onto a feature another track follows reports that spot under
    its own id. Only one of the two observations is kept, whichever row comes first: with
    the predicted pose, the one whose triangulated point fits; without one, the one that
    moved less since the previous image (the other jumped)."""
    from vio_backend.core.track_factors import TrackFactors
    from vio_backend.core.types import EstimatorStats, FeatureFrame

    stats = EstimatorStats()
    factors = TrackFactors(CFG, stats)
    builder = factors.smart
    poses = _poses(5)
    owner = _track(builder, poses, POINT)
    other_point = POINT + np.array([0.5, -0.4, 1.0])
    slid = _track(builder, poses, other_point)
    owner.track_id = 2  # the smaller id slid: a tie would keep it
    for track in (owner, slid):
        del track.keyframes[4], track.xy[4], track.uv[4], track.cams[4]
        track.point_W = (POINT if track is owner else other_point) if with_pose else None
        factors.tracks.tracks[track.track_id] = track
    spot = _track(builder, poses, POINT, [np.zeros(2)] * 4 + [np.array([0.3, -0.2])])
    ids = np.array([2, 1])
    previous = np.array([owner.xy[3], slid.xy[3]])
    xy = np.array([_track(builder, poses, POINT).xy[4], spot.xy[4]])
    if slid_first:
        ids, previous, xy = ids[::-1].copy(), previous[::-1].copy(), xy[::-1].copy()
    factors.watch(FeatureFrame(9 * 10**8, ids, previous))
    frame = FeatureFrame(10**9, ids, xy)
    factors.watch(frame)
    factors.observe(4, frame, pose=poses[4] if with_pose else None)
    assert stats.features_duplicate == 1
    assert owner.keyframes[-1] == 4 and slid.keyframes[-1] == 3


def test_close_pairs_are_those_of_the_brute_force_search():
    from vio_backend.core.track_factors import _close_pairs

    rng = np.random.default_rng(0)
    found = 0
    for _ in range(200):
        n = int(rng.integers(0, 150))
        uv = rng.random((n, 2)) * rng.choice([5.0, 50.0, 500.0])
        d2 = np.sum((uv[:, None, :] - uv[None, :, :]) ** 2, axis=2)
        expected = np.argwhere(np.triu(d2 <= 1.0, 1))
        np.testing.assert_array_equal(_close_pairs(uv, 1.0), expected.reshape(-1, 2))
        found += len(expected)
    assert found > 1000


@pytest.mark.parametrize("factor, kept", [(1.0, False), (1.5, True)])
def test_the_post_solve_gate_is_looser_by_its_factor(factor, kept):
    """An observation 5 σ off its track's point leaves after a solve at the join gate
    (4 σ), and stays with ``tracks.solved_gate_factor`` 1.5 (6 σ): hysteresis."""
    from vio_backend.core.track_factors import TrackFactors
    from vio_backend.core.types import EstimatorStats

    cfg = CFG.with_values({"tracks.solved_gate_factor": factor})
    stats = EstimatorStats()
    factors = TrackFactors(cfg, stats)
    builder = factors.smart
    poses = _poses(6)
    offsets = [np.zeros(2)] * 6
    offsets[3] = np.array([0.0, 1.0])
    probe = builder.reprojection(_track(builder, poses, POINT, offsets), _values(poses))
    # scale the offset so that the worst whitened error after triangulation is 5 σ
    offsets[3] = offsets[3] * 5.0 / probe.whitened.max()
    track = _track(builder, poses, POINT, offsets)
    assert builder.reprojection(track, _values(poses)).whitened.max() == pytest.approx(5.0, 0.05)
    track.in_graph, track.slot, track.dirty = True, 7, False
    factors.tracks.tracks[track.track_id] = track
    factors.gate_solved(_Solved(_values(poses)), [track])
    assert (len(track) == 6) == kept
    assert stats.outliers_rejected == (0 if kept else 1)
