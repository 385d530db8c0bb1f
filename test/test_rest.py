"""The rest test: a slow cruise with gentle turns fools the IMU statistics, never the images.

Constant velocity is invisible to an IMU, so the detector's IMU half accepts most 1 s
windows of such a cruise; with the feature frames of the same flight it must refuse every
one of them, and still accept a real rest.
"""
from __future__ import annotations

import numpy as np
import pytest

from vio_backend.core.camera import CameraModel
from vio_backend.core.config import Config
from vio_backend.core.geometry import so3_exp, so3_exp_many
from vio_backend.core.rest import RestCheck, RestDetector, _positions
from vio_backend.core.types import FeatureFrame
from vio_backend.sim.features import TrackParams, synthesize_tracks
from vio_backend.sim.imu import ImuNoise, ImuSeries, synthesize_imu
from vio_backend.sim.landmarks import room_landmarks
from vio_backend.sim.trajectory import (NS_PER_S, MotionSpec, Sinusoid, SyntheticTrajectory,
                                        regular_stamps)

CFG = Config()
DURATION_S = 30.0


def cruise_spec(speed: float) -> MotionSpec:
    """Already under way at t = 0 (the envelope has ended: static_s = -ramp_s): about
    ``speed`` m/s forward with smooth speed changes of ±15 %, a slow yaw (up to 0.13 rad/s,
    through zero) and small roll, pitch and height changes."""
    forward_hz, wobble_hz = 0.005, 0.03
    return MotionSpec(
        static_s=-1.0, ramp_s=1.0, center=(0.0, 0.0, 1.5),
        x=(Sinusoid(speed / (2 * np.pi * forward_hz), forward_hz, -0.47),),
        y=(Sinusoid(0.15 * speed / (2 * np.pi * wobble_hz), wobble_hz, 0.5),),
        z=(Sinusoid(0.1, 0.05),),
        yaw=(Sinusoid(1.0, 0.02),), pitch=(Sinusoid(0.02, 0.05),), roll=(Sinusoid(0.02, 0.04),))


def flight(spec: MotionSpec, seed: int,
           features: int = 100) -> tuple[ImuSeries, list[FeatureFrame], np.ndarray]:
    """IMU (datasheet noise), 20 Hz feature frames (1 px noise) in a 50 m hall, and the
    true speed at each frame."""
    trajectory = SyntheticTrajectory(spec)
    rng = np.random.default_rng(seed)
    t_end = trajectory.t0_ns + int(DURATION_S * NS_PER_S)
    imu = synthesize_imu(trajectory, regular_stamps(trajectory.t0_ns, t_end, 200.0),
                         ImuNoise.from_config(CFG), rng)
    stamps = regular_stamps(trajectory.t0_ns, t_end, 20.0)
    state = trajectory.at(stamps)
    # far walls make the images' case hardest: the flow per metre travelled is smallest
    landmarks = room_landmarks(rng, density_per_m2=2.0, lo=(-25, -25, -3), hi=(25, 25, 10))
    frames = [f.to_feature_frame() for f in synthesize_tracks(
        landmarks, stamps, state.R_WB, state.p_W, CameraModel.from_config(CFG), CFG.T_BC,
        TrackParams(target_per_frame=features), rng)]
    return imu, frames, np.linalg.norm(state.v_W, axis=1)


def checks(imu: ImuSeries, frames: list[FeatureFrame], images: bool,
           in_flight: bool = False) -> list[RestCheck]:
    """The detector's answer at every image, as the estimator asks it before starting
    (or, ``in_flight``, as it asks for a zero-velocity update: with the gyro bias known,
    here the true one)."""
    detector = RestDetector(CFG)
    out = []
    for frame in frames:
        if images:
            detector.add_frame(frame)
        keep = (imu.t_ns > frame.t_ns - detector.window_ns) & (imu.t_ns <= frame.t_ns)
        bias = imu.bias_gyro[keep].mean(axis=0) if in_flight and keep.any() else None
        out.append(detector.check(imu.t_ns[keep], imu.acc[keep], imu.gyro[keep],
                                  gyro_bias=bias))
    return out


@pytest.mark.parametrize("speed, seed", [(0.35, 1), (0.6, 2), (0.95, 3)])
def test_a_slow_cruise_is_never_rest_with_images(speed, seed):
    imu, frames, speeds = flight(cruise_spec(speed), seed)
    assert 0.3 <= speeds.min() and speeds.max() <= 1.0 + 0.1
    blind = checks(imu, frames, images=False)
    seeing = checks(imu, frames, images=True)
    fooled = sum(c.at_rest for c in blind)
    # the IMU statistics alone take most of the cruise for rest, and say so
    assert fooled > 0.5 * len(frames)
    assert all(c.reason == "at rest by the IMU alone" and not c.by_images
               for c in blind if c.at_rest)
    assert not any(c.at_rest for c in seeing)
    flows = [c.flow_px for c in seeing if c.flow_px is not None]
    print(f"{speed} m/s: IMU alone fooled in {fooled}/{len(frames)} windows; with images "
          f"never; smallest flow {min(flows):.1f} px")
    assert len(flows) > 0.9 * len(frames) - 20  # every window covered by images is judged


@pytest.mark.parametrize("speed, seed", [(0.35, 1), (0.6, 2)])
def test_in_flight_a_slow_cruise_is_never_rest_either(speed, seed):
    """In flight the gyro's rotation is taken out of the tracks: the cruise's translation
    still shows."""
    imu, frames, _ = flight(cruise_spec(speed), seed)
    seeing = checks(imu, frames, images=True, in_flight=True)
    assert not any(c.at_rest for c in seeing)
    flows = [c.flow_px for c in seeing if c.flow_px is not None]
    print(f"{speed} m/s in flight: smallest flow {min(flows):.1f} px")
    assert len(flows) > 0.9 * len(frames) - 20


def test_in_flight_a_rest_that_tilts_is_rest():
    """A rig on the ground that sways by half a degree (rotors spinning up) moves the
    tracks by a few pixels and the camera by well under a millimetre: without the gyro's
    rotation taken out that reads as motion, with it as the rest it is."""
    spec = MotionSpec(static_s=-1.0, ramp_s=1.0, x=(), y=(), z=(), yaw=(),
                      pitch=(Sinusoid(0.008, 0.2),), roll=(Sinusoid(0.006, 0.15, 0.3),))
    trajectory = SyntheticTrajectory(spec)
    rng = np.random.default_rng(5)
    t_end = trajectory.t0_ns + 6 * NS_PER_S
    imu = synthesize_imu(trajectory, regular_stamps(trajectory.t0_ns, t_end, 200.0),
                         ImuNoise.from_config(CFG), rng)
    stamps = regular_stamps(trajectory.t0_ns, t_end, 20.0)
    state = trajectory.at(stamps)
    frames = [f.to_feature_frame() for f in synthesize_tracks(
        room_landmarks(rng), stamps, state.R_WB, state.p_W, CameraModel.from_config(CFG),
        CFG.T_BC, TrackParams(target_per_frame=100), rng)]
    raw = [c for c in checks(imu, frames, images=True) if c.flow_px is not None]
    derotated = [c for c in checks(imu, frames, images=True, in_flight=True)
                 if c.reason != "not enough IMU data yet"]
    assert sum(not c.at_rest for c in raw) > 0.3 * len(raw)  # the sway reads as motion
    assert len(derotated) > 60
    assert all(c.at_rest and c.by_images for c in derotated)
    assert max(c.flow_px for c in derotated) < 0.7 * CFG["init.rest_max_flow_px"]


@pytest.mark.parametrize("features, outliers", [(100, 0.0), (30, 0.1)])
def test_a_real_rest_is_confirmed_by_the_images(features, outliers):
    """3 s of exact rest with 1 px feature noise (and outliers): accepted by the images."""
    spec = MotionSpec(static_s=3.0)
    trajectory = SyntheticTrajectory(spec)
    rng = np.random.default_rng(7)
    t_end = trajectory.t0_ns + 3 * NS_PER_S
    imu = synthesize_imu(trajectory, regular_stamps(trajectory.t0_ns, t_end, 200.0),
                         ImuNoise.from_config(CFG), rng)
    stamps = regular_stamps(trajectory.t0_ns, t_end, 20.0)
    state = trajectory.at(stamps)
    frames = [f.to_feature_frame() for f in synthesize_tracks(
        room_landmarks(rng), stamps, state.R_WB, state.p_W, CameraModel.from_config(CFG),
        CFG.T_BC, TrackParams(target_per_frame=features, outlier_fraction=outliers), rng)]
    judged = [c for c in checks(imu, frames, images=True) if c.reason != "not enough IMU data yet"]
    assert len(judged) > 30
    confirmed = [c for c in judged if c.at_rest]
    # a noisy window may be refused (a later start), never taken on the IMU's word alone
    assert len(confirmed) >= 0.95 * len(judged)
    assert all(c.by_images and c.reason == "at rest" for c in confirmed)
    assert np.median([c.flow_px for c in judged]) < 0.7 * CFG["init.rest_max_flow_px"]


def test_images_that_start_late_are_waited_for():
    """IMU at rest, but the first images arrived less than a window ago: wait for them
    instead of starting on the IMU alone."""
    detector = RestDetector(CFG)
    t = np.arange(201) * 5_000_000
    acc = np.tile([9.81, 0.0, 0.0], (len(t), 1))
    gyro = np.zeros((len(t), 3))
    ids = np.arange(20)
    xy = np.random.default_rng(0).uniform(-0.5, 0.5, (20, 2))
    for stamp in t[-10::2]:
        detector.add_frame(FeatureFrame(int(stamp), ids, xy))
    check = detector.check(t, acc, gyro)
    assert not check.at_rest
    assert check.reason == "images do not cover the rest window yet"


def test_track_positions_are_per_track_medians():
    """The window's head and tail positions: each track's median over the frames, as
    np.median of its own rows (odd and even counts, tracks seen in some frames only)."""
    rng = np.random.default_rng(4)
    frames = [FeatureFrame(i, ids, rng.normal(size=(len(ids), 2)))
              for i, ids in enumerate(rng.choice(40, size=rng.integers(5, 30), replace=False)
                                      for _ in range(6))]
    got = _positions(frames)
    ids = np.concatenate([f.ids for f in frames])
    xy = np.concatenate([f.xy for f in frames])
    assert set(got) == set(ids.tolist())
    for i, position in got.items():
        np.testing.assert_allclose(position, np.median(xy[ids == i], axis=0), atol=1e-15)


def test_batched_rotation_vectors_match_one_at_a_time():
    rng = np.random.default_rng(5)
    w = rng.normal(size=(40, 3)) * rng.choice([1e-10, 1e-4, 1.0, 3.0], size=(40, 1))
    batch = so3_exp_many(w)
    for row, R in zip(w, batch):
        np.testing.assert_allclose(R, so3_exp(row), atol=1e-14)
