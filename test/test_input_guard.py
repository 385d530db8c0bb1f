"""The last-resort guard of the input adapter: an exception the estimator raises on one
message costs a reset, not the process, in the replay and in the node logic alike.

The estimator is broken on purpose (a monkeypatched method raises) while the rig is
still on the floor in a cut of the bundled bag: after a reset the estimator waits for
rest, so only there can the test see it start again and track the flight that follows.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from vio_backend import cli
from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator
from vio_backend.eval.metrics import ate
from vio_backend.io import messages as m
from vio_backend.io.bag import read_messages
from vio_backend.io.groundtruth import Trajectory, read_trajectory
from vio_backend.ros.logic import NodeLogic

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "mh01_features"
START_S, DURATION_S = 12.0, 20.0  # 7 s on the floor, then 13 s of flight
TYPES = m.RosbagsTypes(get_typestore(Stores.ROS2_JAZZY))
ATE_AFTER_RESET_M = 0.1  # 0.060 m on this cut with and without the reset


def break_keyframes_at(monkeypatch: pytest.MonkeyPatch, stamps_ns: list[int]) -> list[int]:
    """Make ``Estimator._add_keyframe`` raise once at the first keyframe at or after each
    stamp, the way a defect deep in the graph code would; returns the stamps it hit."""
    original = Estimator._add_keyframe
    pending = sorted(stamps_ns)
    hit: list[int] = []

    def broken(self: Estimator, frame: Any, decision: Any) -> Any:
        if pending and frame.t_ns >= pending[0]:
            pending.pop(0)
            hit.append(frame.t_ns)
            raise RuntimeError("Attempting to add a key-value pair with key \"x1\", key "
                               "already exists.\nsecond line of the message")
        return original(self, frame, decision)

    monkeypatch.setattr(Estimator, "_add_keyframe", broken)
    return hit


@pytest.fixture(scope="module")
def cut(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("guard") / "cut"
    assert cli.main(["simulate", str(out), "--from-bag", str(BUNDLED), "--start-offset",
                     str(START_S), "--duration", str(DURATION_S)]) == 0
    return out


def first_stamp(bag: Path) -> int:
    return next(iter(read_messages(bag, ["/imu0"])))[2]


def test_replay_goes_on_after_an_estimator_exception(cut, tmp_path, monkeypatch, capsys):
    capsys.readouterr()
    t0 = first_stamp(cut)
    hit = break_keyframes_at(monkeypatch, [t0 + 4 * 10**9])
    out = tmp_path / "out"
    assert cli.main(["replay", str(cut), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr()
    assert len(hit) == 1
    assert "inputs: 1 estimator exceptions" in printed.out
    warned = [line for line in printed.err.splitlines() if "RuntimeError" in line]
    assert len(warned) == 1
    assert "test_input_guard.py" in warned[0] and "in broken" in warned[0]  # where
    # the stamp of the message being handed in: the IMU sample that completed the image
    stamp = float(warned[0].split("stamped ")[1].split(" s")[0])
    assert hit[0] * 1e-9 <= stamp < hit[0] * 1e-9 + 0.1
    assert "key already exists" in warned[0] and "second line" not in warned[0]

    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["final_state"]["inputs"]["estimator_exceptions"] == 1
    assert metrics["final_state"]["estimator"]["resets"] == 1
    assert metrics["final_state"]["state"] == "tracking"
    estimate = read_trajectory(out / "trajectory.tum")
    after = estimate.t_ns > hit[0]
    assert np.count_nonzero(estimate.t_ns < hit[0]) > 5
    # re-initialized at rest within 2 s, then keyframes to the end of the cut
    assert estimate.t_ns[after][0] - hit[0] < 2 * 10**9
    assert (t0 + DURATION_S * 1e9) - estimate.t_ns[-1] < 0.5e9
    assert np.all(np.diff(estimate.t_ns[after]) < 0.5e9)
    gt = [m.posestamped_to_pose(msg) for _, _, _, msg in read_messages(cut, ["/groundtruth"])]
    reference = Trajectory(np.array([g.t_ns for g in gt], dtype=np.int64),
                           np.array([g.position for g in gt]), np.array([g.quat_xyzw for g in gt]))
    tail = Trajectory(estimate.t_ns[after], estimate.positions[after],
                      estimate.quats_xyzw[after])
    assert ate(tail, reference).rmse_m < ATE_AFTER_RESET_M


def test_node_logic_resets_counts_and_clears_the_path(monkeypatch):
    warnings: list[str] = []
    logic = NodeLogic(Config(), TYPES, warn=warnings.append, wall_clock=lambda: 0.0)
    messages = []
    for topic, _, t_ns, msg in read_messages(BUNDLED, ["/imu0", "/cam0/features"]):
        if messages and t_ns - messages[0][1] > 10 * 10**9:
            break
        messages.append((topic, t_ns, msg))
    t0 = messages[0][1]
    hit = break_keyframes_at(monkeypatch, [t0 + 4 * 10**9, t0 + 7 * 10**9])
    published: list[int] = []
    cleared: list[int] = []
    for topic, t_ns, msg in messages:
        pubs = logic.on_imu(msg) if topic == "/imu0" else logic.on_features(msg)
        published += [m.stamp_to_ns(o.header.stamp) for o in pubs.odometry]
        if pubs.path is not None and not pubs.path.poses:
            cleared.append(t_ns)
    assert len(hit) == 2 and len(cleared) == 2
    values = dict(logic.report().values)
    assert values["estimator_exceptions"] == "2" and values["resets"] == "2"
    assert sum("RuntimeError" in w for w in warnings) == 1  # once per kind
    assert sum("path is cleared" in w for w in warnings) == 2
    for stamp in hit:
        assert any(stamp < t < stamp + 2 * 10**9 for t in published)  # started again
