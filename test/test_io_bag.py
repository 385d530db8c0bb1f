"""Bag reading and writing: round trips, header-stamp order, and one-line errors."""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.typesys import Stores, get_typestore

from vio_backend.core.types import FeatureFrame, ImuSample
from vio_backend.io import messages as m
from vio_backend.io.bag import BagError, BagWriter, bag_summary, read_logged, read_messages

T0 = 1_700_000_000 * 10**9
IMU_DT = 5_000_000
IMU = "sensor_msgs/msg/Imu"
CLOUD = "sensor_msgs/msg/PointCloud"


def imu(t_ns: int) -> ImuSample:
    k = (t_ns - T0) / IMU_DT
    return ImuSample(t_ns, acc=np.array([9.8, 0.0, k]), gyro=np.array([0.0, k, 0.0]))


def write_bag(path: Path, n_imu: int = 400, feature_latency_ns: int = 0,
              storage: str = "mcap") -> None:
    """IMU at 200 Hz logged at its stamp; features at 20 Hz logged ``feature_latency_ns``
    after their stamp, as a tracker would deliver them."""
    with BagWriter(path, storage=storage) as bag:
        bag.add_topic("/imu0", IMU)
        bag.add_topic("/cam0/features", CLOUD)
        bag.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latched=True)
        bag.write("/tf_static", T0, m.tf_static_msg(bag.types, np.eye(4), T0))
        for k in range(n_imu):
            t = T0 + k * IMU_DT
            bag.write("/imu0", t, m.imu_to_msg(bag.types, imu(t)))
            if k % 10 == 0:
                frame = FeatureFrame(t, np.array([k]), np.array([[0.1, 0.2]]))
                bag.write("/cam0/features", t + feature_latency_ns,
                          m.features_to_msg(bag.types, frame))


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_write_and_read_back(tmp_path: Path, storage: str) -> None:
    bag_path = tmp_path / "bag"
    write_bag(bag_path, storage=storage)
    summary = bag_summary(bag_path)
    assert {k: (v.msgtype, v.count) for k, v in summary.topics.items()} == {
        "/imu0": (IMU, 400), "/cam0/features": (CLOUD, 40),
        "/tf_static": ("tf2_msgs/msg/TFMessage", 1)}
    assert summary.duration_s == pytest.approx(399 * IMU_DT / 1e9, abs=1e-6)
    assert "/imu0" in summary.describe()

    out = list(read_messages(bag_path, {"/imu0": IMU, "/cam0/features": CLOUD}))
    assert len(out) == 440
    samples = [m.imu_from_msg(x.msg) for x in out if x.topic == "/imu0"]
    assert [s.t_ns for s in samples] == [T0 + k * IMU_DT for k in range(400)]
    np.testing.assert_array_equal(samples[7].gyro, imu(T0 + 7 * IMU_DT).gyro)
    frames = [m.features_from_msg(x.msg).frame for x in out if x.topic == "/cam0/features"]
    assert [int(f.ids[0]) for f in frames] == list(range(0, 400, 10))


def test_messages_come_in_header_stamp_order(tmp_path: Path) -> None:
    bag_path = tmp_path / "late_features"
    write_bag(bag_path, feature_latency_ns=40_000_000)  # 8 IMU periods late
    out = list(read_messages(bag_path, ["/imu0", "/cam0/features"]))
    stamps = [x.t_ns for x in out]
    assert stamps == sorted(stamps)
    # A feature message follows the IMU sample with the same stamp (ties keep log order).
    first = next(i for i, x in enumerate(out) if x.topic == "/cam0/features")
    assert out[first].t_ns == T0 and out[first - 1].t_ns == T0
    # With a lookahead shorter than the latency, order is not promised, nothing is lost.
    short = list(read_messages(bag_path, ["/imu0", "/cam0/features"], lookahead_ns=10_000_000))
    assert len(short) == len(out)


def test_arrival_order_is_log_order(tmp_path: Path) -> None:
    bag_path = tmp_path / "late_features"
    write_bag(bag_path, n_imu=40, feature_latency_ns=42_000_000)
    out = list(read_messages(bag_path, ["/imu0", "/cam0/features"], arrival_order=True))
    logged = [x.log_ns for x in read_logged(bag_path, ["/imu0", "/cam0/features"])]
    assert logged == sorted(logged) and len(out) == len(logged) == 44
    first = next(i for i, x in enumerate(out) if x.topic == "/cam0/features")
    assert out[first].t_ns == T0 and out[first - 1].t_ns == T0 + 8 * IMU_DT


def test_a_jump_back_in_time_does_not_interleave_the_passes(tmp_path: Path) -> None:
    """A looped recording (stamps start over, log time goes on): the reader yields all of
    the first pass, then the second, still restoring stamp order within each."""
    bag_path = tmp_path / "looped"
    n = 400
    with BagWriter(bag_path) as bag:
        bag.add_topic("/imu0", IMU)
        for k in range(2 * n):
            t = T0 + (k % n) * IMU_DT
            late = 20_000_000 if k % 7 == 3 else 0  # a few samples delivered 20 ms late
            bag.write("/imu0", T0 + k * IMU_DT + late, m.imu_to_msg(bag.types, imu(t)))
    stamps = [x.t_ns for x in read_messages(bag_path, ["/imu0"])]
    expected = [T0 + k * IMU_DT for k in range(n)]
    assert stamps == expected + expected


def test_messages_without_header_use_log_time(tmp_path: Path) -> None:
    bag_path = tmp_path / "bag"
    with BagWriter(bag_path) as bag:
        bag.add_topic("/count", "std_msgs/msg/UInt32")
        for k in range(3):
            bag.write("/count", T0 + k, bag.types.cls("std_msgs/msg/UInt32")(data=k))
    assert [x.t_ns for x in read_messages(bag_path, ["/count"])] == [T0, T0 + 1, T0 + 2]


def test_ros1_bag_is_readable(tmp_path: Path) -> None:
    store = get_typestore(Stores.ROS1_NOETIC)
    T = store.types
    path = tmp_path / "old.bag"
    with Ros1Writer(path) as writer:
        connection = writer.add_connection("/imu0", IMU, typestore=store)
        for k in range(3):
            t = T0 + k * IMU_DT
            stamp = T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)
            vec = T["geometry_msgs/msg/Vector3"](x=1.0, y=2.0, z=float(k))
            msg = T[IMU](header=T["std_msgs/msg/Header"](seq=k, stamp=stamp, frame_id="imu0"),
                         orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                         orientation_covariance=np.zeros(9), angular_velocity=vec,
                         angular_velocity_covariance=np.zeros(9), linear_acceleration=vec,
                         linear_acceleration_covariance=np.zeros(9))
            writer.write(connection, t, store.serialize_ros1(msg, IMU))
    samples = [m.imu_from_msg(x.msg) for x in read_messages(path, {"/imu0": IMU})]
    assert [s.t_ns for s in samples] == [T0, T0 + IMU_DT, T0 + 2 * IMU_DT]
    assert samples[2].acc.tolist() == [1.0, 2.0, 2.0]


def one_line_error(path: Path, topics: dict | list) -> str:
    with pytest.raises(BagError) as error:
        list(read_messages(path, topics))
    text = str(error.value)
    assert "\n" not in text
    return text


def test_missing_path(tmp_path: Path) -> None:
    assert "no such file or directory" in one_line_error(tmp_path / "nope", ["/imu0"])


def test_empty_directory(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    assert "not a readable bag" in one_line_error(tmp_path / "empty", ["/imu0"])


def test_not_a_bag(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is no bag" * 10)
    assert "junk.mcap: not a readable bag" in one_line_error(junk, ["/imu0"])


def test_truncated_mcap(tmp_path: Path) -> None:
    bag_path = tmp_path / "bag"
    write_bag(bag_path)
    mcap = bag_path / "bag.mcap"
    mcap.write_bytes(mcap.read_bytes()[:-200])
    text = one_line_error(bag_path, ["/imu0"])
    assert "not a readable bag" in text and "truncated" in text


def chunk_offsets(data: bytes) -> list[int]:
    """Offsets of the MCAP chunk records (opcode 0x06) in a file."""
    offsets, pos = [], 8
    while pos < len(data) - 8 and data[pos] != 0x02:  # up to the data-end record
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if data[pos] == 0x06:
            offsets.append(pos)
        pos += 9 + length
    return offsets


def test_corruption_mid_read_raises_from_the_iterator(tmp_path: Path) -> None:
    bag_path = tmp_path / "bag"
    write_bag(bag_path, n_imu=12000)  # several 1 MiB chunks
    mcap = bag_path / "bag.mcap"
    data = bytearray(mcap.read_bytes())
    offsets = chunk_offsets(bytes(data))
    assert len(offsets) >= 3
    second = offsets[1] + 9 + 40  # past the chunk's fixed fields, into the zstd frame
    data[second:second + 64] = bytes(range(64))
    mcap.write_bytes(bytes(data))
    received = []
    with pytest.raises(BagError, match="unreadable after"):
        for message in read_messages(bag_path, ["/imu0"]):
            received.append(message.t_ns)
    assert len(received) > 1000  # everything before the bad chunk arrived first
    assert received == sorted(received)


def test_bag_without_the_topics(tmp_path: Path) -> None:
    bag_path = tmp_path / "bag"
    write_bag(bag_path, n_imu=10)
    text = one_line_error(bag_path, ["/cam1/features", "/imu1"])
    assert "none of the topics /cam1/features, /imu1" in text and "/imu0" in text


def test_wrong_type_on_a_known_topic(tmp_path: Path) -> None:
    bag_path = tmp_path / "bag"
    write_bag(bag_path, n_imu=10)
    text = one_line_error(bag_path, {"/imu0": CLOUD})
    assert "topic /imu0 has type sensor_msgs/msg/Imu, expected sensor_msgs/msg/PointCloud" in text


def test_writer_refuses_an_existing_path(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="exists already"):
        BagWriter(tmp_path)
