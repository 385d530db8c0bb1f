"""Stereo feature messages on the monocular estimator: cam1 rows are dropped at the input
adapter, counted and warned about once, and the trajectory is that of the cam0-only bag,
for the three stereo layouts of DESIGN §3. The core itself keeps one row per track id of
cam0, so a frame with repeated ids (which used to crash the graph update) is harmless."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from stereo_layouts import LAYOUTS, SHIFT, stereo_copy, write_stereo_cut
from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.core.extrinsic_check import ExtrinsicCheck
from vio_backend.core.types import FeatureFrame
from vio_backend.io.bag import read_messages
from vio_backend.io.inputs import InputAdapter
from vio_backend.io.messages import RosbagsTypes, features_from_msg, imu_from_msg
from vio_backend.replay import ReplayResult, run_replay

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "mh01_features"
# 7 s on the floor, lift-off, 7 s of flight: tracks join at rest and in motion
START_S, DURATION_S = 12.0, 14.0
N_CAMS = {"vins-mono": 2}


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str | None, Path]:
    root = tmp_path_factory.mktemp("stereo")
    return {layout: write_stereo_cut(BUNDLED, root / f"bag-{layout}", layout, START_S,
                                     DURATION_S) for layout in (None, *LAYOUTS)}


def replay(bag: Path, out: Path, layout: str | None) -> ReplayResult:
    cfg = Config({"features.n_cams": N_CAMS.get(layout, 1)})
    return run_replay(bag, out, cfg, stream=None)


@pytest.fixture(scope="module")
def mono(bags, tmp_path_factory) -> ReplayResult:
    return replay(bags[None], tmp_path_factory.mktemp("out") / "mono", None)


def test_the_rewritten_messages_are_stereo(bags):
    types = RosbagsTypes()
    msg = next(iter(read_messages(bags[None], ["/cam0/features"])))[3]
    for layout in LAYOUTS:
        parsed = features_from_msg(stereo_copy(msg, layout, types), N_CAMS.get(layout, 1))
        frame = parsed.frame
        assert parsed.dropped == 0 and len(frame) == 2 * len(msg.points)
        assert np.array_equal(frame.camera_ids, np.tile([0, 1], len(msg.points)))
        assert np.array_equal(frame.ids[::2], frame.ids[1::2])
        assert np.allclose(frame.xy[1::2, 0] - frame.xy[::2, 0], SHIFT, atol=1e-6)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_stereo_layouts_replay_as_the_cam0_bag(bags, mono, tmp_path, layout):
    result = replay(bags[layout], tmp_path / layout, layout)
    assert result.error is None and len(mono.outputs) > 40
    assert len(result.outputs) == len(mono.outputs)
    for a, b in zip(result.outputs, mono.outputs):
        assert a.estimate.t_ns == b.estimate.t_ns
        assert np.allclose(a.estimate.p_WB, b.estimate.p_WB, atol=1e-9)
        assert np.allclose(a.estimate.R_WB, b.estimate.R_WB, atol=1e-9)
    inputs = result.metrics["final_state"]["inputs"]
    cam0_rows = sum(len(msg.points) for _, _, _, msg
                    in read_messages(bags[None], ["/cam0/features"]))
    assert inputs["features_other_camera"] == cam0_rows  # one cam1 row per cam0 row
    assert inputs["estimator_exceptions"] == 0 and inputs["dropped_features"] == 0
    assert result.metrics["final_state"]["estimator"]["features_refused"] == 0
    warned = [w for w in result.warnings if "camera_id 1" in w]
    assert len(warned) == 1 and "only cam0" in warned[0]
    assert mono.metrics["final_state"]["inputs"]["features_other_camera"] == 0


def frames_with_repeated_ids(bag: Path) -> list[tuple[str, Any]]:
    """The cut's messages as core inputs, every frame given a second row of each id
    (another camera, or the same camera with another point)."""
    out: list[tuple[str, Any]] = []
    for topic, _, _, msg in read_messages(bag, ["/imu0", "/cam0/features"]):
        if topic == "/imu0":
            out.append((topic, imu_from_msg(msg)))
            continue
        frame = features_from_msg(msg).frame
        n = len(frame)
        again = np.arange(n) % 2  # half of them in cam1, half repeated in cam0
        out.append((topic, FeatureFrame(
            frame.t_ns, np.r_[frame.ids, frame.ids[::-1]],
            np.r_[frame.xy, frame.xy[::-1] + 0.05],
            np.r_[frame.camera_ids, again])))
    return out


def test_the_core_keeps_one_cam0_row_per_track(bags, mono):
    """Straight into the estimator, bypassing the adapter: no crash, the same result."""
    estimator = Estimator(Config())
    outputs = []
    for topic, item in frames_with_repeated_ids(bags[None]):
        outputs += (estimator.add_imu(item) if topic == "/imu0"
                    else estimator.add_features(item))
    assert len(outputs) == len(mono.outputs)
    for a, b in zip(outputs, mono.outputs):
        assert np.allclose(a.estimate.p_WB, b.estimate.p_WB, atol=1e-9)
    frames = mono.metrics["final_state"]["estimator"]["frames"]
    rows = sum(len(msg.points) for _, _, _, msg in read_messages(bags[None], ["/cam0/features"]))
    assert estimator.stats.frames == frames
    assert estimator.stats.features_refused == rows  # every second row of each id


def test_of_camera_keeps_the_first_finite_row_of_each_id():
    frame = FeatureFrame(5, np.array([3, 3, 4, 5, 5, 6]),
                         np.array([[0.1, 0.1], [0.2, 0.2], [0.3, 0.3], [np.nan, 0.0],
                                   [0.5, 0.5], [0.6, 0.6]]),
                         np.array([0, 0, 1, 0, 0, 0]))
    kept, left_out = frame.of_camera(0)
    assert kept.ids.tolist() == [3, 5, 6] and left_out == 3
    assert np.allclose(kept.xy, [[0.1, 0.1], [0.5, 0.5], [0.6, 0.6]])
    same, none = kept.of_camera(0)
    assert same is kept and none == 0


def test_a_frame_needs_one_row_per_feature():
    with pytest.raises(ValueError, match="one row per feature"):
        FeatureFrame(5, np.array([1, 2]), np.zeros((3, 2)))


def test_the_adapter_drops_other_cameras_and_warns_once():
    frames: list[FeatureFrame] = []
    estimator = type("Recorder", (), {"cfg": Config(),
                                      "add_features": lambda self, f: frames.append(f) or [],
                                      "extrinsic_check": ExtrinsicCheck(Config().T_BC[:3, :3])})()
    warnings: list[str] = []
    adapter = InputAdapter(estimator, warn=warnings.append)  # type: ignore[arg-type]
    types = RosbagsTypes()
    msg = next(iter(read_messages(BUNDLED, ["/cam0/features"])))[3]
    for layout in LAYOUTS[:2]:
        adapter.on_features(stereo_copy(msg, layout, types))
    assert [len(f) for f in frames] == [len(msg.points)] * 2
    assert all(np.all(f.camera_ids == 0) for f in frames)
    assert adapter.counters.features_other_camera == 2 * len(msg.points)
    assert len(warnings) == 1
