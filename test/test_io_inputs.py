"""The input adapter's raw-pixel path: tracks published as distorted pixels are undistorted
with the configured intrinsics or with camera_info, in the node and the replay alike."""
from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from vio_backend.core.camera import CameraModel
from vio_backend.core.config import Config
from vio_backend.core.extrinsic_check import ExtrinsicCheck
from vio_backend.io import messages as m
from vio_backend.io.bag import BagWriter, read_messages
from vio_backend.io.inputs import InputAdapter
from vio_backend.replay import run_replay

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "mh01_features"
RAW = Config({"features.raw_pixels": True})


def bag_messages(topic: str, count: int) -> list[Any]:
    return [msg for _, _, _, msg in itertools.islice(read_messages(BUNDLED, [topic]), count)]


@pytest.fixture(scope="module")
def clouds() -> list[Any]:
    return bag_messages("/cam0/features", 40)


@pytest.fixture(scope="module")
def camera_info() -> Any:
    return bag_messages("/cam0/camera_info", 1)[0]


def recording_adapter(cfg: Config, **kw: Any) -> tuple[InputAdapter, list]:
    """An adapter whose estimator only records the frames it is given."""
    frames: list = []
    estimator = SimpleNamespace(cfg=cfg, add_features=lambda f: frames.append(f) or [],
                                extrinsic_check=ExtrinsicCheck(cfg.T_BC[:3, :3]))
    warnings: list[str] = []
    adapter = InputAdapter(estimator, warn=warnings.append, **kw)  # type: ignore[arg-type]
    adapter.warnings = warnings  # type: ignore[attr-defined]
    return adapter, frames


def test_settings_come_from_the_configuration():
    adapter, _ = recording_adapter(Config({"features.raw_pixels": True, "features.n_cams": 2,
                                           "features.use_camera_info": False}))
    assert adapter.raw_pixels and adapter.n_cams == 2 and not adapter.use_camera_info
    assert not adapter.wants_camera_info
    adapter, _ = recording_adapter(Config())
    assert not adapter.raw_pixels and adapter.n_cams == 1 and not adapter.wants_camera_info
    assert np.allclose(adapter.camera.K, Config().K)


def test_raw_pixels_undistort_to_the_bags_normalized_points(clouds):
    """The bundled bag's points are its noisy pixels undistorted with the config's
    calibration, so undistorting the u, v channels must give them back."""
    plain, plain_frames = recording_adapter(Config())
    raw, raw_frames = recording_adapter(RAW)
    for msg in clouds:
        plain.on_features(msg)
        raw.on_features(msg)
    assert len(raw_frames) == len(clouds)
    for a, b in zip(plain_frames, raw_frames):
        assert a.t_ns == b.t_ns
        assert np.array_equal(a.ids, b.ids)
        # float32 storage of pixels and points bounds the agreement (~1e-7 normalized)
        assert np.abs(a.xy - b.xy).max() < 2e-6
    assert raw.counters.dropped_features == 0


def test_camera_info_intrinsics_replace_the_configured_ones(clouds, camera_info):
    msg = clouds[5]
    configured, frames_cfg = recording_adapter(RAW)
    configured.on_features(msg)

    same, frames_same = recording_adapter(RAW)
    same.on_camera_info(camera_info)
    same.on_features(msg)
    assert same.camera_source == "camera_info"
    assert np.abs(frames_same[0].xy - frames_cfg[0].xy).max() < 1e-9

    # A camera_info with other intrinsics changes the result as that model says it must.
    K = np.asarray(camera_info.k, dtype=float).reshape(3, 3).copy()
    K[0, 0] *= 1.1
    other_info = replace(camera_info, k=K.ravel())
    other, frames_other = recording_adapter(RAW)
    other.on_camera_info(other_info)
    other.on_features(msg)
    expected = m.camera_from_info(other_info).undistort(m.features_from_msg(msg).uv)
    assert np.allclose(frames_other[0].xy, expected, atol=1e-12)
    assert np.abs(frames_other[0].xy[:, 0] - frames_cfg[0].xy[:, 0]).max() > 1e-3

    # With use_camera_info false the message is counted and ignored.
    ignoring, frames_ign = recording_adapter(Config({"features.raw_pixels": True,
                                                     "features.use_camera_info": False}))
    ignoring.on_camera_info(other_info)
    ignoring.on_features(msg)
    assert ignoring.counters.camera_info_messages == 1
    assert ignoring.camera_source == "configured"
    assert np.abs(frames_ign[0].xy - frames_cfg[0].xy).max() < 1e-9


def test_unusable_camera_info_is_reported_and_ignored(clouds, camera_info):
    adapter, frames = recording_adapter(RAW)
    adapter.on_camera_info(replace(camera_info, distortion_model="rational_polynomial",
                                   d=np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.3])))
    assert adapter.counters.malformed_camera_info == 1
    assert adapter.camera_source == "configured"
    assert any("camera_info ignored" in w for w in adapter.warnings)  # type: ignore[attr-defined]
    adapter.on_features(clouds[0])
    assert len(frames) == 1


def test_points_are_the_pixels_when_there_are_no_uv_channels():
    camera = CameraModel.from_config(Config())
    rng = np.random.default_rng(3)
    xy_true = rng.uniform(-0.4, 0.4, size=(25, 2))
    uv, valid = camera.project(np.column_stack([xy_true, np.ones(25)]))
    assert valid.all()
    frame = m.FeatureFrame(1_000_000_000, np.arange(25), uv)
    msg = m.features_to_msg(m.RosbagsTypes(), frame)  # points = pixels, no u/v channels
    adapter, frames = recording_adapter(RAW)
    adapter.on_features(msg)
    # float32 pixels: about 3e-5 px, i.e. 1e-7 in normalized coordinates
    assert np.abs(frames[0].xy - xy_true).max() < 1e-6


def test_non_finite_undistortion_drops_the_feature(clouds):
    adapter, frames = recording_adapter(RAW)
    real = adapter.camera

    def undistort(uv):
        xy = real.undistort(uv)
        xy[0] = np.nan
        return xy

    adapter.camera = SimpleNamespace(undistort=undistort)  # type: ignore[assignment]
    adapter.on_features(clouds[0])
    n = len(m.features_from_msg(clouds[0]).frame)
    assert len(frames[0]) == n - 1
    assert adapter.counters.dropped_features == 1


def write_segment(path: Path, seconds: float, raw: bool) -> None:
    """The bundled bag's first ``seconds``; with ``raw`` the feature points are replaced by
    the distorted pixels (and the u, v channels removed), as a raw-pixel tracker sends."""
    topics = {"/imu0": "sensor_msgs/msg/Imu", "/cam0/features": "sensor_msgs/msg/PointCloud",
              "/cam0/camera_info": "sensor_msgs/msg/CameraInfo",
              "/groundtruth": "geometry_msgs/msg/PoseStamped"}
    with BagWriter(path) as writer:
        for topic, msgtype in topics.items():
            writer.add_topic(topic, msgtype)
        t0 = None
        for topic, _, t_ns, msg in read_messages(BUNDLED, topics):
            t0 = t_ns if t0 is None else t0
            if t_ns - t0 > seconds * 1e9:
                break
            if raw and topic == "/cam0/features":
                parsed = m.features_from_msg(msg)
                msg = m.features_to_msg(writer.types, replace(parsed.frame, xy=parsed.uv),
                                        velocities=parsed.velocity)
            writer.write(topic, t_ns, msg)


def test_replay_of_raw_pixel_tracks_matches_the_normalized_bag(tmp_path):
    """Through the whole replay: a bag whose tracks are raw pixels, replayed with
    features.raw_pixels, gives the same keyframes as the bag with normalized points."""
    write_segment(tmp_path / "normalized", 30.0, raw=False)
    write_segment(tmp_path / "raw", 30.0, raw=True)
    cfg = Config()
    ref = run_replay(tmp_path / "normalized", tmp_path / "out_n", cfg, stream=None)
    got = run_replay(tmp_path / "raw", tmp_path / "out_r", cfg.with_values(
        {"features.raw_pixels": True}), stream=None)
    assert ref.error is None and got.error is None
    assert len(ref.outputs) > 50
    assert [o.estimate.t_ns for o in got.outputs] == [o.estimate.t_ns for o in ref.outputs]
    p_ref = np.array([o.estimate.p_WB for o in ref.outputs])
    p_got = np.array([o.estimate.p_WB for o in got.outputs])
    assert np.abs(p_ref - p_got).max() < 5e-3
    assert got.metrics["final_state"]["inputs"]["camera_info_messages"] > 0
    # Without the parameter the same bag reads pixels as normalized points: nonsense.
    wrong = run_replay(tmp_path / "raw", tmp_path / "out_w", cfg, stream=None)
    assert [o.estimate.t_ns for o in wrong.outputs] != [o.estimate.t_ns for o in ref.outputs]
