"""The bag player's timing and names, without rclpy."""
from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from vio_backend.io.bag import read_messages
from vio_backend.ros.playback import Schedule, is_latched, publish_name

BUNDLED = Path(__file__).resolve().parents[1] / "bags" / "mh01_features"


def test_names():
    assert publish_name("/imu0") == "imu0"  # relative: the player's namespace applies
    assert publish_name("/cam0/features") == "cam0/features"
    assert publish_name("/tf_static") == "/tf_static" and publish_name("/tf") == "/tf"
    assert is_latched("/tf_static") and not is_latched("/imu0")


def stream(stamps_ms):
    return [("/t", "std_msgs/msg/Empty", int(t * 1e6), None) for t in stamps_ms]


@pytest.mark.parametrize("rate", [1.0, 2.0, 0.5])
def test_offsets_follow_the_stamps_at_the_rate(rate):
    due = list(Schedule(rate)(stream([1000, 1005, 1010, 1010, 1500])))
    assert [d.wall_offset_s for d in due] == pytest.approx(
        [0.0, 0.005 / rate, 0.010 / rate, 0.010 / rate, 0.5 / rate])
    assert [d.publish_clock for d in due] == [True, True, True, False, True]


def test_a_late_message_is_due_at_once_and_never_sets_the_clock_back():
    due = list(Schedule(1.0)(stream([0, 10, 8, 20])))
    assert [d.wall_offset_s for d in due] == pytest.approx([0.0, 0.01, 0.01, 0.02])
    assert [d.publish_clock for d in due] == [True, True, False, True]


def test_rate_must_be_positive():
    with pytest.raises(ValueError):
        Schedule(0.0)


def test_the_bundled_bag_plays_in_stamp_order_with_the_clock_first():
    topics = ["/imu0", "/cam0/features", "/tf_static", "/groundtruth"]
    due = list(itertools.islice(Schedule(1.0)(read_messages(BUNDLED, topics)), 2000))
    assert due[0].wall_offset_s == 0.0 and due[0].publish_clock
    assert all(b.wall_offset_s >= a.wall_offset_s for a, b in zip(due, due[1:]))
    assert {d.topic for d in due} == set(topics)
    clock_stamps = [d.t_ns for d in due if d.publish_clock]
    assert clock_stamps == sorted(set(clock_stamps))
    assert 4.0 < due[-1].wall_offset_s < 5.5  # 2000 messages, about 420 per second
