"""Track synthesis: measurements reproject from the truth, ids are never reused, counts and
outlier fractions are as asked, and velocities are finite differences."""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from vio_backend.core.camera import CameraModel
from vio_backend.core.config import Config
from vio_backend.sim.features import SyntheticFrame, TrackParams, synthesize_tracks
from vio_backend.sim.landmarks import room_landmarks, shell_landmarks, surrounding_landmarks
from vio_backend.sim.trajectory import SyntheticTrajectory, regular_stamps

CFG = Config()
CAMERA = CameraModel.from_config(CFG)


@lru_cache(maxsize=4)
def run(outlier_fraction: float = 0.0, target: int = 120, seconds: float = 20.0,
        pixel_noise: float = 1.0) -> tuple[SyntheticFrame, ...]:
    trajectory = SyntheticTrajectory()
    t = regular_stamps(trajectory.t0_ns, trajectory.t0_ns + round(seconds * 1e9), 20.0)
    state = trajectory.at(t)
    landmarks = room_landmarks(np.random.default_rng(1))
    params = TrackParams(target_per_frame=target, outlier_fraction=outlier_fraction,
                         pixel_noise=pixel_noise)
    return tuple(synthesize_tracks(landmarks, t, state.R_WB, state.p_W, CAMERA, CFG.T_BC,
                                   params, np.random.default_rng(2)))


def true_normalized(frame: SyntheticFrame) -> np.ndarray:
    """x/z, y/z of each tracked landmark in the camera at the frame's true pose."""
    trajectory = SyntheticTrajectory()
    state = trajectory.at(np.array([frame.t_ns]))
    R_WC = state.R_WB[0] @ CFG.T_BC[:3, :3]
    p_WC = state.p_W[0] + state.R_WB[0] @ CFG.T_BC[:3, 3]
    landmarks = room_landmarks(np.random.default_rng(1))[frame.landmark_ids]
    P = (landmarks - p_WC) @ R_WC
    assert np.all(P[:, 2] > 0.1)
    return P[:, :2] / P[:, 2:]


def test_measurements_reproject_from_truth() -> None:
    frames = run()
    f = CAMERA.K[0, 0]
    for frame in frames[::25]:
        truth = true_normalized(frame)
        # the noise-free pixel is the true landmark's projection ...
        np.testing.assert_allclose(CAMERA.undistort(frame.uv_true), truth, atol=1e-9)
        # ... and the published coordinates are K⁻¹ of the undistorted noisy pixel, within
        # the 1 px noise (5 σ bound; undistortion shrinks pixel errors towards the corners
        # by at most the local magnification, < 1.6 here)
        np.testing.assert_allclose(frame.xy, CAMERA.undistort(frame.uv), atol=1e-12)
        assert np.abs(frame.xy - truth).max() * f < 5.0 * 1.6
    errors = np.concatenate([np.linalg.norm(fr.uv - fr.uv_true, axis=1) for fr in frames])
    assert np.sqrt(np.mean(errors**2) / 2.0) == pytest.approx(1.0, rel=0.05)


def test_ids_are_never_reused() -> None:
    frames = run()
    seen_last: dict[int, int] = {}
    landmark_of: dict[int, int] = {}
    for k, frame in enumerate(frames):
        assert len(set(frame.ids.tolist())) == len(frame)
        for track, landmark in zip(frame.ids.tolist(), frame.landmark_ids.tolist()):
            if track in seen_last:
                assert seen_last[track] == k - 1, "a track reappeared after ending"
                assert landmark_of[track] == landmark
            seen_last[track] = k
            landmark_of[track] = landmark
    assert len(landmark_of) > len(set(landmark_of.values()))  # landmarks re-detected, new ids


def test_counts_and_lifetimes() -> None:
    frames = run()
    counts = np.array([len(f) for f in frames])
    assert counts.min() >= 110 and counts.max() <= 120
    lifetimes = np.bincount(np.concatenate([f.ids for f in frames]))
    lifetimes = lifetimes[lifetimes > 0]
    assert 8 < np.median(lifetimes) < 40 and lifetimes.max() > 60
    small = run(target=20)
    assert all(len(f) == 20 for f in small)


def test_features_spread_over_the_image() -> None:
    frame = run()[-1]
    cells = (frame.uv_true[:, 0] // (CAMERA.width / 4)).astype(int) * 3 + (
        frame.uv_true[:, 1] // (CAMERA.height / 3)).astype(int)
    assert len(np.unique(cells)) >= 10  # of 12 coarse cells


def test_outlier_fraction_is_respected() -> None:
    frames = run(outlier_fraction=0.05)
    outlier = np.concatenate([f.outlier for f in frames])
    n = len(outlier)
    assert abs(outlier.mean() - 0.05) < 4 * np.sqrt(0.05 * 0.95 / n)
    error = np.concatenate([np.linalg.norm(f.uv - f.uv_true, axis=1) for f in frames])
    assert np.all(error[~outlier] < 6.0)
    assert np.median(error[outlier]) > 50.0
    assert not np.concatenate([f.outlier for f in run()]).any()


def test_velocity_is_the_normalized_finite_difference() -> None:
    frames = run(pixel_noise=0.0)
    previous, current = frames[100], frames[101]
    dt = (current.t_ns - previous.t_ns) / 1e9
    before = dict(zip(previous.ids.tolist(), previous.xy))
    for track, xy, velocity in zip(current.ids.tolist(), current.xy, current.velocity):
        if track in before:
            np.testing.assert_allclose(velocity, (xy - before[track]) / dt)
        else:
            assert velocity.tolist() == [0.0, 0.0]
    assert np.all(frames[0].velocity == 0.0)


def test_deterministic() -> None:
    a, b = run(), run.__wrapped__()
    assert all(np.array_equal(x.uv, y.uv) and np.array_equal(x.ids, y.ids) for x, y in zip(a, b))


def test_landmark_maps() -> None:
    rng = np.random.default_rng(0)
    room = room_landmarks(rng)
    assert np.all(room >= [-5.1, -5.1, -0.1]) and np.all(room <= [5.1, 5.1, 4.1])
    on_a_surface = np.min(np.abs(np.concatenate([room + [5, 5, 0], [5, 5, 4] - room], axis=1)),
                          axis=1)
    assert on_a_surface.max() <= 0.1 + 1e-12
    path = np.array([[0.0, 0.0, 1.0], [4.0, 2.0, 2.0]])
    hall = surrounding_landmarks(path, rng)
    horizontal = np.maximum(np.maximum(-hall[:, :2], hall[:, :2] - [4.0, 2.0]), 0).max(axis=1)
    walls = hall[(hall[:, 2] > 0.0) & (hall[:, 2] < 5.0)]
    assert horizontal.max() <= 8.0 and len(walls) > 100
    assert hall[:, 2].min() >= 1.0 - 1.5 and hall[:, 2].max() <= 2.0 + 6.0
    with pytest.raises(ValueError):
        shell_landmarks(np.ones(3), np.zeros(3), np.zeros(3), np.ones(3), 1.0, rng)


def test_bad_parameters() -> None:
    with pytest.raises(ValueError, match="outlier_fraction"):
        TrackParams(outlier_fraction=1.5)
    with pytest.raises(ValueError, match="target_per_frame"):
        TrackParams(target_per_frame=0)
