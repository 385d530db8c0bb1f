"""Every camera of a stereo rig reaches the estimator through the input adapter: the three
stereo layouts of DESIGN §3 (named channels with ``camera_id``, the unnamed 6-channel
VINS-Fusion order, the 5-channel VINS-Mono order with ``features.n_cams`` 2), on real
serialized messages, with mono and stereo configurations; raw pixels undistorted with each
camera's own model, which a camera_info of that camera (and only that camera) replaces."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from vio_backend.core.camera import CameraModel
from vio_backend.core.config import Config, load_config
from vio_backend.core.extrinsic_check import ExtrinsicCheck
from vio_backend.io import messages as m
from vio_backend.io.inputs import NO_CAM1_WARN_AFTER, InputAdapter, camera_info_topic

REPO = Path(__file__).resolve().parents[1]
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
TYPES = m.RosbagsTypes(TYPESTORE)
T_NS = 1_403_636_580_013_555_456
LAYOUTS = ("named", "unnamed", "vins-mono")
STEREO = load_config(REPO / "config" / "euroc_stereo.yaml")
MONO = load_config(REPO / "config" / "euroc.yaml")
# cam1 deliberately unlike cam0 (EuRoC's two cameras are nearly alike): another focal
# length and principal point, and the other distortion model
CAM1 = {"camera1.intrinsics": [350.0, 355.0, 360.0, 250.0],
        "camera1.distortion_model": "equidistant",
        "camera1.distortion_coefficients": [-0.01, 0.02, -0.005, 0.001]}
RAW = {"features.raw_pixels": True}


def config(base: Config, layout: str = "named", values: dict | None = None) -> Config:
    """``base`` with ``features.n_cams`` 2 for the VINS-Mono layout, and ``values``."""
    changes = {"features.n_cams": 2} if layout == "vins-mono" else {}
    return base.with_values({**changes, **(values or {})})


def cdr(msg: Any) -> Any:
    """The message as a subscriber gets it: serialized, then deserialized."""
    return TYPESTORE.deserialize_cdr(TYPESTORE.serialize_cdr(msg, msg.__msgtype__),
                                     msg.__msgtype__)


def cloud(layout: str, ids: np.ndarray, cams: np.ndarray, points: np.ndarray,
          uv: np.ndarray, t_ns: int = T_NS) -> Any:
    """A sensor_msgs/PointCloud of one stereo pair in ``layout``, CDR round-tripped."""
    n = len(ids)
    velocity = np.column_stack([np.linspace(-0.1, 0.1, n), np.linspace(0.2, -0.2, n)])
    columns = {"id": ids, "camera_id": cams, "u": uv[:, 0], "v": uv[:, 1],
               "velocity_x": velocity[:, 0], "velocity_y": velocity[:, 1]}
    if layout == "named":
        # by name, in an order of their own
        order = ("camera_id", "u", "v", "id", "velocity_y", "velocity_x")
    elif layout == "unnamed":
        order = m.VINS_FUSION_ORDER
    else:
        columns["id"] = ids * 2 + cams  # feature_id * n_cams + camera
        order = m.VINS_MONO_ORDER
    channel = TYPES.cls("sensor_msgs/msg/ChannelFloat32")
    point = TYPES.cls("geometry_msgs/msg/Point32")
    sec, nanosec = m.ns_to_stamp_fields(t_ns)
    header = TYPES.cls("std_msgs/msg/Header")(
        stamp=TYPES.cls("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec),
        frame_id="cam0")
    return cdr(TYPES.cls("sensor_msgs/msg/PointCloud")(
        header=header,
        points=[point(x=float(x), y=float(y), z=1.0) for x, y in points],
        channels=[channel(name=name if layout == "named" else "",
                          values=TYPES.float32_seq(columns[name])) for name in order]))


def recording_adapter(cfg: Config) -> tuple[InputAdapter, list, list[str]]:
    """An adapter whose estimator only records the frames it is handed."""
    frames: list = []
    estimator = SimpleNamespace(cfg=cfg, add_features=lambda f: frames.append(f) or [],
                                extrinsic_check=ExtrinsicCheck(cfg.T_BC[:3, :3]))
    warnings: list[str] = []
    adapter = InputAdapter(estimator, warn=warnings.append)  # type: ignore[arg-type]
    return adapter, frames, warnings


def f32(values: np.ndarray) -> np.ndarray:
    return np.asarray(values, dtype=np.float32).astype(float)


@pytest.fixture(scope="module")
def pair() -> SimpleNamespace:
    """A stereo pair: 12 tracks, 8 of them matched in cam1 (same id), 2 seen by cam1 only;
    pixels projected with each camera's model of the CAM1 configuration."""
    rng = np.random.default_rng(7)
    cfg = STEREO.with_values(CAM1)
    models = [CameraModel.from_config(cfg, c) for c in (0, 1)]
    ids = np.r_[np.arange(12), np.arange(8), 20, 21]
    cams = np.r_[np.zeros(12, int), np.ones(10, int)]
    xy = rng.uniform(-0.35, 0.35, size=(len(ids), 2))
    uv = np.empty_like(xy)
    for c, model in enumerate(models):
        rows = cams == c
        uv[rows], valid = model.project(np.column_stack([xy[rows], np.ones(rows.sum())]))
        assert valid.all()
    return SimpleNamespace(cfg=cfg, models=models, ids=ids, cams=cams, xy=xy, uv=uv)


# ----------------------------------------------------------------------- layouts


@pytest.mark.parametrize("layout", LAYOUTS)
def test_stereo_configuration_hands_both_cameras_to_the_estimator(pair, layout):
    msg = cloud(layout, pair.ids, pair.cams, pair.xy, pair.uv)
    adapter, frames, warnings = recording_adapter(config(STEREO, layout))
    assert adapter.camera_count == 2
    adapter.on_features(msg)
    (frame,) = frames
    assert frame.t_ns == T_NS
    assert frame.ids.tolist() == pair.ids.tolist()
    assert frame.camera_ids.tolist() == pair.cams.tolist()
    assert np.array_equal(frame.xy, f32(pair.xy))  # normalized points, as sent
    assert adapter.counters.features_other_camera == 0
    assert adapter.counters.dropped_features == 0 and not warnings


@pytest.mark.parametrize("layout", LAYOUTS)
def test_mono_configuration_drops_cam1_and_says_why(pair, layout):
    msg = cloud(layout, pair.ids, pair.cams, pair.xy, pair.uv)
    adapter, frames, warnings = recording_adapter(config(MONO, layout))
    adapter.on_features(msg)
    adapter.on_features(msg)
    cam0 = pair.cams == 0
    for frame in frames:
        assert frame.ids.tolist() == pair.ids[cam0].tolist()
        assert np.all(frame.camera_ids == 0)
        assert np.array_equal(frame.xy, f32(pair.xy[cam0]))
    assert adapter.counters.features_other_camera == 2 * np.count_nonzero(~cam0)
    (warning,) = warnings
    assert "camera_id 1 dropped" in warning and "cameras.count is 1" in warning
    assert "only cam0 is" in warning and "features_other_camera" in warning


def test_cameras_beyond_the_rig_are_dropped_in_stereo_too(pair):
    cams = pair.cams.copy()
    cams[-2:] = [2, 3]
    adapter, frames, warnings = recording_adapter(STEREO)
    adapter.on_features(cloud("named", pair.ids, cams, pair.xy, pair.uv))
    (frame,) = frames
    assert frame.camera_ids.tolist() == cams[:-2].tolist()
    assert adapter.counters.features_other_camera == 2
    (warning,) = warnings
    assert "camera_id 2, 3 dropped" in warning and "cameras.count is 2" in warning
    assert "cam0 and cam1 are" in warning


# ----------------------------------------------------------------------- raw pixels


def invert_projection(model: CameraModel, uv: np.ndarray) -> np.ndarray:
    """Normalized coordinates whose projection is ``uv``, by Newton's method on the
    model's own (numpy) projection: independent of the OpenCV undistortion."""
    xy = (uv - model.K[:2, 2]) / model.K[[0, 1], [0, 1]]
    h = 1e-7
    for _ in range(30):
        def f(p: np.ndarray) -> np.ndarray:
            return model.project(np.column_stack([p, np.ones(len(p))]))[0]
        r = f(xy) - uv
        jx = (f(xy + [h, 0.0]) - f(xy - [h, 0.0])) / (2 * h)
        jy = (f(xy + [0.0, h]) - f(xy - [0.0, h])) / (2 * h)
        J = np.stack([jx, jy], axis=2)  # (n, 2 rows of uv, 2 columns of xy)
        xy = xy - np.linalg.solve(J, r[..., None])[..., 0]
    assert np.abs(f(xy) - uv).max() < 1e-9
    return xy


@pytest.mark.parametrize("layout", LAYOUTS)
def test_each_cameras_raw_pixels_are_undistorted_with_its_own_model(pair, layout):
    cfg = config(pair.cfg, layout, RAW)
    # the points carry garbage: with raw pixels only u, v count
    msg = cloud(layout, pair.ids, pair.cams, np.full_like(pair.xy, 0.5), pair.uv)
    adapter, frames, _ = recording_adapter(cfg)
    adapter.on_features(msg)
    (frame,) = frames
    assert frame.camera_ids.tolist() == pair.cams.tolist()
    uv32 = f32(pair.uv)  # what the float32 channels hold
    for c, model in enumerate(pair.models):
        rows = pair.cams == c
        expected = invert_projection(model, uv32[rows])
        assert np.abs(frame.xy[rows] - expected).max() < 1e-9
        # float32 pixels: within 1e-6 of the points they were projected from
        assert np.abs(frame.xy[rows] - pair.xy[rows]).max() < 1e-6
    # the same cam1 pixels undistorted with cam0's model would be far off
    cam1 = pair.cams == 1
    wrong = pair.models[0].undistort(uv32[cam1])
    assert np.abs(wrong - frame.xy[cam1]).max() > 1e-2
    assert adapter.counters.dropped_features == 0


def test_a_pixel_of_cam1_is_normalized_with_cam1s_intrinsics():
    """One pixel, exact in float32, seen by both cameras of an undistorted rig: each row
    is (u - cu) / fu, (v - cv) / fv with its own camera's K."""
    cfg = STEREO.with_values({**CAM1, **RAW, "camera.distortion_model": "none",
                              "camera1.distortion_model": "none"})
    uv = np.array([[400.5, 260.25], [400.5, 260.25]])
    adapter, frames, _ = recording_adapter(cfg)
    adapter.on_features(cloud("named", np.array([4, 4]), np.array([0, 1]), np.zeros((2, 2)), uv))
    (frame,) = frames
    for row, c in enumerate((0, 1)):
        fu, fv, cu, cv = cfg[("camera" if c == 0 else "camera1") + ".intrinsics"]
        expected = [(400.5 - cu) / fu, (260.25 - cv) / fv]
        assert np.allclose(frame.xy[row], expected, rtol=0, atol=1e-9)
    assert np.abs(frame.xy[0] - frame.xy[1]).max() > 1e-2


def test_mono_raw_pixels_are_undistorted_as_before(pair):
    """One camera: cam0's rows with cam0's model, as the single-model adapter did."""
    cfg = config(MONO, values=RAW)
    adapter, frames, _ = recording_adapter(cfg)
    adapter.on_features(cloud("named", pair.ids, pair.cams, pair.xy, pair.uv))
    cam0 = pair.cams == 0
    expected = CameraModel.from_config(cfg).undistort(f32(pair.uv))[cam0]
    assert np.array_equal(frames[0].xy, expected)
    assert adapter.camera_sources == ["configured"] and adapter.camera_source == "configured"
    assert adapter.counters.features_other_camera == np.count_nonzero(~cam0)


def info(model: CameraModel, frame_id: str) -> Any:
    return cdr(m.camera_info_msg(TYPES, model, T_NS, frame_id=frame_id))


def test_a_cam1_camera_info_changes_only_cam1s_rows(pair):
    cfg = config(pair.cfg, values=RAW)
    msg = cloud("named", pair.ids, pair.cams, pair.xy, pair.uv)
    adapter, frames, _ = recording_adapter(cfg)
    adapter.on_features(msg)
    other1 = CameraModel(pair.models[1].K * [[1.08], [1.05], [1]], "radtan",
                         [-0.2, 0.05, 0.001, -0.0005], (752, 480))
    adapter.on_camera_info(info(other1, "cam1"), 1)
    assert adapter.camera_sources == ["configured", "camera_info"]
    assert adapter.camera_source == "configured"
    adapter.on_features(msg)
    cam0, cam1 = pair.cams == 0, pair.cams == 1
    assert np.array_equal(frames[1].xy[cam0], frames[0].xy[cam0])
    assert np.abs(frames[1].xy[cam1] - frames[0].xy[cam1]).min() > 1e-4
    expected = invert_projection(m.camera_from_info(info(other1, "cam1")), f32(pair.uv[cam1]))
    assert np.abs(frames[1].xy[cam1] - expected).max() < 1e-9

    # and cam0's own camera_info changes cam0's rows only
    other0 = CameraModel(pair.models[0].K * [[0.95], [0.97], [1]], "radtan",
                         pair.models[0].coefficients, (752, 480))
    adapter.on_camera_info(info(other0, "cam0"), 0)
    assert adapter.camera_sources == ["camera_info", "camera_info"]
    adapter.on_features(msg)
    assert np.array_equal(frames[2].xy[cam1], frames[1].xy[cam1])
    assert np.abs(frames[2].xy[cam0] - frames[1].xy[cam0]).min() > 1e-4
    assert adapter.counters.camera_info_messages == 2


def test_camera_info_of_a_camera_not_in_use_is_counted_and_ignored(pair):
    adapter, frames, warnings = recording_adapter(config(MONO, values=RAW))
    msg = cloud("named", pair.ids, pair.cams, pair.xy, pair.uv)
    adapter.on_features(msg)
    adapter.on_camera_info(info(pair.models[1], "cam1"), 1)
    adapter.on_features(msg)
    assert adapter.counters.camera_info_messages == 1
    assert adapter.camera_sources == ["configured"]
    assert np.array_equal(frames[0].xy, frames[1].xy)
    with pytest.raises(ValueError, match="camera 2"):
        adapter.on_camera_info(info(pair.models[1], "cam2"), 2)


def test_an_unusable_cam1_camera_info_keeps_cam1s_model(pair):
    cfg = config(pair.cfg, values=RAW)
    adapter, _, warnings = recording_adapter(cfg)
    bad = replace(info(pair.models[1], "cam1"), distortion_model="fisheye62")
    adapter.on_camera_info(bad, 1)
    assert adapter.counters.malformed_camera_info == 1
    assert adapter.camera_sources == ["configured", "configured"]
    assert np.array_equal(adapter.cameras[1].K, pair.models[1].K)
    (warning,) = warnings
    assert warning.startswith("cam1 camera_info ignored") and "of cam1" in warning


@pytest.mark.parametrize("cfg, topics", [
    (MONO, []),
    (MONO.with_values({"features.raw_pixels": True}), [("cam0/camera_info", 0)]),
    (STEREO, []),
    (STEREO.with_values({"features.raw_pixels": True}),
     [("cam0/camera_info", 0), ("cam1/camera_info", 1)]),
    (STEREO.with_values({"features.raw_pixels": True, "features.use_camera_info": False}), []),
])
def test_camera_info_topics_a_host_subscribes(cfg, topics):
    adapter, _, _ = recording_adapter(cfg)
    assert adapter.camera_info_topics() == topics
    assert [camera_info_topic(c) for _, c in topics] == [t for t, _ in topics]
    assert len(adapter.cameras) == cfg["cameras.count"]


def test_a_stereo_configuration_without_cam1_rows_says_so_once(pair):
    """A 5-channel stereo stream read with features.n_cams 1 has no cam1 rows: the
    adapter warns once, naming the parameter, and the estimator runs on cam0."""
    cam0 = pair.cams == 0
    msg = cloud("named", pair.ids[cam0], pair.cams[cam0], pair.xy[cam0], pair.uv[cam0])
    adapter, frames, warnings = recording_adapter(config(STEREO, "named"))
    for _ in range(2 * NO_CAM1_WARN_AFTER):
        adapter.on_features(msg)
    assert len(frames) == 2 * NO_CAM1_WARN_AFTER
    (warning,) = warnings
    assert "cameras.count is 2" in warning and "features.n_cams 2" in warning
    # with cam1 rows from the start nothing is said
    adapter, _, warnings = recording_adapter(config(STEREO, "named"))
    stereo = cloud("named", pair.ids, pair.cams, pair.xy, pair.uv)
    for _ in range(2 * NO_CAM1_WARN_AFTER):
        adapter.on_features(stereo)
    assert warnings == []
