"""A node slower than its inputs sheds load instead of losing them: the lag monitor's
rules, the effort levels, and the node's logic fed by a player at 2x and 4x with the
clock driven by the time its callbacks really take."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from vio_backend.core.config import Config
from vio_backend.core.effort import effort_levels
from vio_backend.core.estimator import Estimator
from vio_backend.eval.metrics import ate
from vio_backend.io import messages as m
from vio_backend.io.bag import read_messages
from vio_backend.io.groundtruth import Trajectory
from vio_backend.ros.load import RECOVER_NS, SETTLE_NS, LoadShedder
from vio_backend.ros.logic import NodeLogic
from vio_backend.ros.paced import paced_run

BUNDLED = Path(__file__).resolve().parents[1] / "bags" / "mh01_features"
TYPES = m.RosbagsTypes(get_typestore(Stores.ROS2_JAZZY))
S = 1_000_000_000


def test_constant_delay_is_not_lag_and_growing_delay_raises_the_level_step_by_step():
    shedder = LoadShedder(max_lag_ns=S // 2, max_level=3)
    offset = 1_700_000_000 * S  # a clock far from the stamps: a constant, not lag
    for i in range(100):
        assert shedder.observe(offset + i * S // 10, i * S // 10) is None
    assert shedder.level == 0 and shedder.lag_ns == 0
    # now the node falls behind, slowly (0.02 s per 0.1 s of data), then fast (0.1 s)
    changes = []
    lag = 0
    for i in range(100, 200):
        t = i * S // 10
        lag += S // 50 if i < 150 else S // 10
        level = shedder.observe(offset + t + lag, t)
        if level is not None:
            changes.append((t, level, shedder.lag_ns))
    assert [level for _, level, _ in changes] == [1, 2, 3]
    assert changes[0][2] > S // 2 >= changes[0][2] - S // 50  # raised as soon as over
    assert changes[2][0] - changes[1][0] >= SETTLE_NS
    assert shedder.raised == 3


def test_a_lag_beyond_twice_the_bound_raises_two_levels_at_once():
    shedder = LoadShedder(max_lag_ns=S // 2, max_level=3)
    shedder.observe(0, 0)
    assert shedder.observe(S + 2 * S, S) == 2


def test_level_comes_down_after_a_calm_spell_and_a_jump_back_forgets_the_delays():
    shedder = LoadShedder(max_lag_ns=S // 2, max_level=3, level=2)
    t, changes = 0, []
    while t < 12 * S:
        level = shedder.observe(t + 10_000_000, t)  # 10 ms behind: calm
        if level is not None:
            changes.append((t, level))
        t += S // 20
    assert [level for _, level in changes] == [1, 0]
    assert changes[0][0] >= RECOVER_NS
    shedder.observe(5 * S + 3 * S, 5 * S)  # time went back: the old minima are void
    assert shedder.lag_ns == 0


def test_effort_levels_get_cheaper_and_keep_the_configured_floor():
    cfg = Config({"tracks.max_features": 100, "node.min_features_under_load": 40})
    levels = effort_levels(cfg)
    assert levels[0].max_features == 100
    assert levels[0].min_keyframe_interval_s == cfg["keyframe.min_interval_s"]
    for cheaper, dearer in zip(levels[1:], levels):
        assert cheaper.max_features <= dearer.max_features
        assert cheaper.min_keyframe_interval_s >= dearer.min_keyframe_interval_s
        assert cheaper.max_iterations <= dearer.max_iterations
    assert levels[-1].max_features == 40
    assert levels[-1].min_keyframe_interval_s <= cfg["keyframe.max_interval_s"]
    estimator = Estimator(cfg)
    assert estimator.set_effort(99) == levels[-1]
    assert estimator.vision.max_features == 40
    assert estimator.policy.min_interval_ns == int(levels[-1].min_keyframe_interval_s * 1e9)
    assert estimator.set_effort(0) == levels[0]


@pytest.fixture(scope="module")
def bag_messages() -> tuple[list[tuple[str, Any]], Trajectory]:
    topics = {"/imu0": "sensor_msgs/msg/Imu", "/cam0/features": "sensor_msgs/msg/PointCloud",
              "/groundtruth": "geometry_msgs/msg/PoseStamped"}
    msgs, truth = [], []
    for topic, _, _, msg in read_messages(BUNDLED, topics):
        if topic == "/groundtruth":
            pose = m.posestamped_to_pose(msg)
            truth.append((pose.t_ns, pose.position, pose.quat_xyzw))
        else:
            msgs.append((topic, msg))
    reference = Trajectory(np.array([r[0] for r in truth]), np.array([r[1] for r in truth]),
                           np.array([r[2] for r in truth]))
    return msgs, reference


def _trajectory(odometry: list[Any]) -> Trajectory:
    pose = [o.pose.pose for o in odometry]
    return Trajectory(np.array([m.stamp_to_ns(o.header.stamp) for o in odometry]),
                      np.array([[p.position.x, p.position.y, p.position.z] for p in pose]),
                      np.array([[p.orientation.x, p.orientation.y, p.orientation.z,
                                 p.orientation.w] for p in pose]))


@pytest.mark.slow
@pytest.mark.parametrize("rate", [2.0, 4.0])
def test_node_fed_faster_than_it_can_solve_sheds_load_and_loses_no_imu_sample(bag_messages,
                                                                             rate):
    """The bundled bag at 2x and 4x its rate (at full effort this machine's node runs at
    about 4-5x real time when quiet, so 4x overflows the queues without shedding)."""
    msgs, reference = bag_messages
    warnings: list[str] = []
    logic = NodeLogic(Config(), TYPES, warn=warnings.append)
    run = paced_run(logic, msgs, rate, logic.queue_depth)
    report = dict(logic.report().values)
    assert run.lost["/imu0"] == 0 and report["imu_samples_missing"] == "0"
    assert run.lost["/cam0/features"] == 0
    assert report["state"] == "tracking"
    assert report["solver_failures"] == "0" and report["resets"] == "0"
    # behind by less than a second of data at worst: the level went up in time
    assert run.max_behind_s * rate < 1.5
    result = ate(_trajectory(run.keyframes), reference)
    assert result.coverage > 0.95
    assert result.rmse_m < 0.15  # offline at full effort: 0.05 m
    raised = [w for w in warnings if "shedding load" in w]
    assert len(raised) == logic.load.raised
