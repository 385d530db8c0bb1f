"""The gates' batched triangulation against GTSAM's own (the smart factor's ``point``):
the same status and the same point, on random tracks of every kind."""
import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from vio_backend.core.config import Config
from vio_backend.core.smart_factors import SmartFactorBuilder, triangulation_angle_deg
from vio_backend.core.tracks import Track
from vio_backend.core.triangulation import VALID, Triangulated

CFG = Config()
STATUS = {gtsam.TriangulationResult.Status.VALID: "valid",
          gtsam.TriangulationResult.Status.DEGENERATE: "degenerate",
          gtsam.TriangulationResult.Status.BEHIND_CAMERA: "behind camera",
          gtsam.TriangulationResult.Status.OUTLIER: "outlier",
          gtsam.TriangulationResult.Status.FAR_POINT: "far point"}


def _random_track(builder, rng):
    """A point seen from 2-20 poses: baselines from none to metres, depths from behind the
    first camera to beyond the distance threshold, 1 px noise and some 8 px outliers."""
    m = int(rng.integers(2, 20))
    spread = 0.3 * rng.random()
    poses = [gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.1, 3)), rng.normal(0, spread, 3))
             for _ in range(m)]
    values = gtsam.Values()
    for i, pose in enumerate(poses):
        values.insert(X(i), pose)
    R_WC, p_WC = builder.camera_poses(poses)
    point = p_WC[0] + R_WC[0] @ np.array([rng.normal(), rng.normal(), rng.uniform(-1, 50)])
    track = Track(1)
    for i in range(m):
        p_C = R_WC[i].T @ (point - p_WC[i])
        xy = p_C[:2] / p_C[2]
        noise = rng.normal(0, 1, 2) * (8.0 if rng.random() < 0.1 else 1.0)
        track.add(i, xy, builder.pixels(xy[None])[0] + noise)
    return track, values


def test_batched_triangulation_matches_gtsam():
    builder = SmartFactorBuilder(CFG)
    rng = np.random.default_rng(4)
    seen = set()
    for _ in range(400):
        track, values = _random_track(builder, rng)
        reference = builder.build(track).point(values)
        ours = builder.reprojection(track, values)
        assert ours.status == STATUS[reference.status]
        seen.add(ours.status)
        if reference.valid():
            expected = np.asarray(reference.get())
            assert np.linalg.norm(ours.point_W - expected) <= 1e-8 * np.linalg.norm(expected)
    assert seen == {"valid", "outlier", "far point", "behind camera"}


def test_many_tracks_at_once_equal_one_at_a_time():
    builder = SmartFactorBuilder(CFG)
    rng = np.random.default_rng(5)
    tracks, cameras = [], {}
    for j in range(30):
        track, original = _random_track(builder, rng)
        values = gtsam.Values()  # keyframes of its own
        for kf in track.keyframes:
            values.insert(X(100 * j + kf), original.atPose3(X(kf)))
        track.keyframes = [100 * j + kf for kf in track.keyframes]
        cameras.update(builder.cameras(values, track.keyframes))
        tracks.append((track, values))
    found = builder.reprojections([t for t, _ in tracks], cameras)
    for i, (track, values) in enumerate(tracks):
        single = builder.reprojection(track, values)
        if single.point_W is None:
            assert np.all(np.isnan(found.points_W[i]))
            continue
        assert np.allclose(found.points_W[i], single.point_W, rtol=1e-12)
        assert np.allclose(found.errors(i), single.whitened, rtol=1e-9)
        _, centers = builder.camera_poses([values.atPose3(X(kf)) for kf in track.keyframes])
        assert found.parallax_deg[i] == pytest.approx(
            triangulation_angle_deg(single.point_W, centers), abs=1e-6)


def test_leave_one_out_matches_triangulating_each_subset():
    """The batched leave-one-out names the observation a one-by-one search names: drop
    each in turn, keep the drops that leave a valid track within the gate, take the one
    with the smallest worst error."""
    builder = SmartFactorBuilder(CFG)
    rng = np.random.default_rng(6)
    tracks, cameras = [], {}
    for j in range(60):
        track, original = _random_track(builder, rng)
        values = gtsam.Values()
        for kf in track.keyframes:
            values.insert(X(100 * j + kf), original.atPose3(X(kf)))
        track.keyframes = [100 * j + kf for kf in track.keyframes]
        cameras.update(builder.cameras(values, track.keyframes))
        tracks.append(track)
    gate = 4.0
    culprits = builder.culprits(tracks, cameras, gate)
    named = 0
    for track, culprit in zip(tracks, culprits):
        expected, best = -1, np.inf
        if len(track) >= 3:
            for j in range(len(track)):
                rest = Track(track.track_id, [kf for i, kf in enumerate(track.keyframes) if i != j],
                             [], [uv for i, uv in enumerate(track.uv) if i != j])
                found = builder.reprojections([rest], cameras, parallax=False)
                worst = found.errors(0).max() if found.status[0] == VALID else np.inf
                if worst <= gate and worst < best:
                    expected, best = j, worst
        assert culprit == expected
        named += expected >= 0
    assert named >= 5


def test_worst_observation_of_every_track_matches_argmax_per_track():
    """The gates take each track's worst observation from one vectorized pass; it must be
    np.argmax's answer track by track, ties (first one) and empty tracks included."""
    rng = np.random.default_rng(5)
    lengths = rng.integers(0, 7, size=200)
    starts = np.concatenate([[0], np.cumsum(lengths)])
    whitened = np.round(rng.exponential(size=starts[-1]) * 2) / 2  # rounding makes ties
    whitened[rng.integers(0, len(whitened), 5)] = np.inf  # behind a camera
    n = len(lengths)
    found = Triangulated(np.zeros(n, int), np.zeros((n, 3)), np.zeros(n), np.zeros(n),
                         whitened, starts)
    index, value = found.worst()
    ties = 0
    for t in range(n):
        errors = found.errors(t)
        if len(errors) == 0:
            assert (index[t], value[t]) == (-1, -np.inf)
            continue
        assert index[t] == int(np.argmax(errors))
        assert value[t] == errors.max()
        ties += np.count_nonzero(errors == errors.max()) > 1
    assert ties > 10
    only_nan = Triangulated(np.zeros(2, int), np.zeros((2, 3)), np.zeros(2), np.zeros(2),
                            np.array([np.nan, np.nan, np.nan]), np.array([0, 2, 3]))
    index, value = only_nan.worst()
    assert list(index) == [-1, -1] and np.isnan(value).all()
