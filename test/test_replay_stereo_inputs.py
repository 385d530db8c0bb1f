"""The offline replay's input wiring for a stereo bag (DESIGN §4): one PointCloud per stereo
pair on /cam0/features with ``camera_id``, raw pixels, and each camera's camera_info on
/cam0/camera_info and /cam1/camera_info. Checked at the estimator's door: the frames the
replay hands to ``Estimator.add_features`` (what the core does with cam1 is its own
business)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from vio_backend.core.camera import CameraModel
from vio_backend.core.config import load_config
from vio_backend.core.estimator import Estimator
from vio_backend.core.types import FeatureFrame
from vio_backend.io import messages as m
from vio_backend.io.bag import BagWriter, read_messages
from vio_backend.replay import ReplayResult, run_replay

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "mh01_features"
SECONDS = 4.0
RAW = {"features.raw_pixels": True}
STEREO = load_config(REPO / "config" / "euroc_stereo.yaml").with_values(RAW)
MONO = load_config(REPO / "config" / "euroc.yaml").with_values(RAW)
# what cam1's camera_info says: unlike the camera1.* parameters, so that using it shows
CAM1_INFO = CameraModel(np.array([[420.0, 0.0, 370.0], [0.0, 425.0, 245.0], [0.0, 0.0, 1.0]]),
                        "radtan", [-0.25, 0.06, 0.0002, -0.0001], (752, 480))
SHIFT = 0.02  # cam1 sees each point this much further right (normalized)


def stereo_raw_bag(path: Path) -> dict[str, Any]:
    """The bundled bag's first seconds as a stereo raw-pixel bag; returns what went in."""
    topics = {"/imu0": "sensor_msgs/msg/Imu", "/cam0/features": "sensor_msgs/msg/PointCloud",
              "/cam0/camera_info": "sensor_msgs/msg/CameraInfo",
              "/cam1/camera_info": "sensor_msgs/msg/CameraInfo"}
    truth: dict[int, np.ndarray] = {}  # stamp -> cam1's normalized points
    with BagWriter(path) as writer:
        for topic, msgtype in topics.items():
            writer.add_topic(topic, msgtype)
        t0 = None
        for topic, _, t_ns, msg in read_messages(BUNDLED, list(topics)[:3]):
            t0 = t_ns if t0 is None else t0
            if t_ns - t0 > SECONDS * 1e9:
                break
            if topic == "/cam0/camera_info":
                # each camera's own, just before the image (same stamp, earlier log time)
                writer.write(topic, t_ns - 1000, msg)
                writer.write("/cam1/camera_info", t_ns - 1000,
                             m.camera_info_msg(writer.types, CAM1_INFO, t_ns, "cam1"))
                continue
            if topic == "/cam0/features":
                parsed = m.features_from_msg(msg)
                frame = parsed.frame
                xy1 = frame.xy + [SHIFT, 0.0]
                uv1, valid = CAM1_INFO.project(np.column_stack([xy1, np.ones(len(frame))]))
                assert valid.all()
                truth[t_ns] = xy1
                n = len(frame)
                pair = FeatureFrame(t_ns, np.r_[frame.ids, frame.ids], np.r_[frame.xy, xy1],
                                    np.r_[np.zeros(n, int), np.ones(n, int)])
                msg = m.features_to_msg(writer.types, pair, uv=np.r_[parsed.uv, uv1])
            writer.write(topic, t_ns, msg)
    return {"truth": truth, "images": len(truth)}


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    path = tmp_path_factory.mktemp("stereo") / "raw"
    return path, stereo_raw_bag(path)


def replay_recording(bag: Path, out: Path, cfg: Any,
                     monkeypatch: pytest.MonkeyPatch) -> tuple[ReplayResult, list[FeatureFrame]]:
    frames: list[FeatureFrame] = []
    add_features = Estimator.add_features

    def recording(self: Estimator, frame: FeatureFrame) -> Any:
        frames.append(frame)
        return add_features(self, frame)

    monkeypatch.setattr(Estimator, "add_features", recording)
    return run_replay(bag, out, cfg, stream=None), frames


def test_stereo_replay_routes_cam1_camera_info_to_cam1(bag, tmp_path, monkeypatch):
    path, made = bag
    result, frames = replay_recording(path, tmp_path / "out", STEREO, monkeypatch)
    assert result.error is None
    state = result.metrics["final_state"]
    assert state["camera_sources"] == ["camera_info", "camera_info"]
    inputs = state["inputs"]
    assert inputs["camera_info_messages"] == 2 * made["images"]
    assert inputs["features_other_camera"] == 0 and inputs["malformed_camera_info"] == 0
    assert len(frames) == made["images"]
    configured1 = CameraModel.from_config(STEREO, 1)
    for frame in frames:
        cam1 = frame.camera_ids == 1
        assert cam1.any() and (~cam1).any()
        # cam1's float32 pixels, undistorted with cam1's camera_info model
        assert np.abs(frame.xy[cam1] - made["truth"][frame.t_ns]).max() < 2e-6
    # the camera1.* parameters would have given something else
    last = frames[-1]
    uv = CAM1_INFO.project(np.column_stack([made["truth"][last.t_ns],
                                            np.ones(np.count_nonzero(last.camera_ids == 1))]))[0]
    assert np.abs(configured1.undistort(uv) - last.xy[last.camera_ids == 1]).max() > 1e-2


def test_mono_replay_of_the_stereo_bag_reads_cam0_only(bag, tmp_path, monkeypatch):
    path, made = bag
    result, frames = replay_recording(path, tmp_path / "out", MONO, monkeypatch)
    assert result.error is None
    state = result.metrics["final_state"]
    assert state["camera_sources"] == ["camera_info"]
    inputs = state["inputs"]
    assert inputs["camera_info_messages"] == made["images"]  # /cam1/camera_info not read
    cam1_rows = sum(len(xy) for xy in made["truth"].values())
    assert inputs["features_other_camera"] == cam1_rows
    assert all(np.all(f.camera_ids == 0) for f in frames)
    assert any("cameras.count is 1" in w for w in result.warnings)
