"""Message conversion: every builder survives CDR serialization and reads back; the feature
layouts of DESIGN §3 (named, VINS-Mono, VINS-Fusion) and their malformed variants."""
from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from vio_backend.core.camera import CameraModel
from vio_backend.core.config import Config
from vio_backend.core.geometry import quat_to_rot, so3_exp
from vio_backend.core.types import FeatureFrame, ImuSample, NavEstimate
from vio_backend.io import messages as m

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
TYPES = m.RosbagsTypes(TYPESTORE)
T_NS = 1_403_636_579_763_555_999


def cdr_round_trip(msg: Any) -> Any:
    data = TYPESTORE.serialize_cdr(msg, msg.__msgtype__)
    return TYPESTORE.deserialize_cdr(data, msg.__msgtype__)


def cloud(channels: list[tuple[str, list[float]]], points: list[tuple[float, float]],
          t_ns: int = T_NS) -> Any:
    """A PointCloud built by hand, as a foreign tracker would publish it."""
    sec, nanosec = m.ns_to_stamp_fields(t_ns)
    msg = TYPES.cls("sensor_msgs/msg/PointCloud")(
        header=TYPES.cls("std_msgs/msg/Header")(
            stamp=TYPES.cls("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec),
            frame_id="cam0"),
        points=[TYPES.cls("geometry_msgs/msg/Point32")(x=x, y=y, z=1.0) for x, y in points],
        channels=[TYPES.cls("sensor_msgs/msg/ChannelFloat32")(
            name=name, values=np.asarray(values, dtype=np.float32)) for name, values in channels])
    return cdr_round_trip(msg)


POINTS = [(0.1, -0.2), (0.3, 0.4), (-0.5, 0.25)]


def test_stamps_are_exact() -> None:
    for t in (0, 1, T_NS, -1, 2**62 + 7):
        sec, nanosec = m.ns_to_stamp_fields(t)
        assert 0 <= nanosec < 10**9
        assert m.stamp_to_ns(SimpleNamespace(sec=sec, nanosec=nanosec)) == t


def test_imu_round_trip() -> None:
    sample = ImuSample(T_NS, acc=np.array([9.7, 0.1, -0.2]), gyro=np.array([0.01, -0.02, 0.3]))
    msg = cdr_round_trip(m.imu_to_msg(TYPES, sample))
    assert msg.header.frame_id == "imu0"
    assert msg.orientation_covariance[0] == -1.0
    back = m.imu_from_msg(msg)
    assert back.t_ns == T_NS
    np.testing.assert_array_equal(back.acc, sample.acc)
    np.testing.assert_array_equal(back.gyro, sample.gyro)


def test_features_round_trip_named() -> None:
    frame = FeatureFrame(T_NS, np.array([4, 17, 123456]), np.array(POINTS),
                         np.array([0, 1, 0]))
    uv = np.array([[10.5, 20.25], [300.0, 200.0], [751.0, 479.0]])
    vel = np.array([[0.1, 0.2], [0.0, -0.3], [1.5, 0.0]])
    msg = cdr_round_trip(m.features_to_msg(TYPES, frame, uv=uv, velocities=vel))
    assert [c.name for c in msg.channels] == ["id", "u", "v", "velocity_x", "velocity_y",
                                              "camera_id"]
    assert msg.header.frame_id == "cam0" and msg.points[0].z == 1.0
    parsed = m.features_from_msg(msg)
    assert parsed.dropped == 0 and parsed.frame.t_ns == T_NS
    np.testing.assert_array_equal(parsed.frame.ids, frame.ids)
    np.testing.assert_array_equal(parsed.frame.camera_ids, frame.camera_ids)
    np.testing.assert_allclose(parsed.frame.xy, frame.xy, rtol=1e-7)
    np.testing.assert_allclose(parsed.uv, uv, rtol=1e-7)
    np.testing.assert_allclose(parsed.velocity, vel, rtol=1e-7)


def test_features_without_uv_or_velocity() -> None:
    frame = FeatureFrame(T_NS, np.array([1, 2, 3]), np.array(POINTS))
    parsed = m.features_from_msg(cdr_round_trip(m.features_to_msg(TYPES, frame)))
    assert parsed.uv is None
    np.testing.assert_array_equal(parsed.velocity, np.zeros((3, 2)))
    np.testing.assert_array_equal(parsed.frame.camera_ids, [0, 0, 0])


def test_named_channels_in_any_order_with_extras() -> None:
    msg = cloud([("velocity_y", [0, 0, 1]), ("intensity", [5, 5, 5]), ("v", [7, 8, 9]),
                 ("id", [30, 10, 20]), ("u", [1, 2, 3]), ("velocity_x", [0, 2, 0]),
                 ("", [9, 9, 9])], POINTS)
    parsed = m.features_from_msg(msg)
    np.testing.assert_array_equal(parsed.frame.ids, [30, 10, 20])
    np.testing.assert_array_equal(parsed.uv, [[1, 7], [2, 8], [3, 9]])
    np.testing.assert_array_equal(parsed.velocity, [[0, 0], [2, 0], [0, 1]])


def test_unnamed_vins_mono_layout() -> None:
    msg = cloud([("", [3, 4, 5]), ("", [1, 2, 3]), ("", [4, 5, 6]), ("", [0.5, 0, 0]),
                 ("", [0, 0.5, 0])], POINTS)
    parsed = m.features_from_msg(msg)
    np.testing.assert_array_equal(parsed.frame.ids, [3, 4, 5])
    np.testing.assert_array_equal(parsed.frame.camera_ids, [0, 0, 0])
    np.testing.assert_array_equal(parsed.uv, [[1, 4], [2, 5], [3, 6]])
    np.testing.assert_array_equal(parsed.velocity, [[0.5, 0], [0, 0.5], [0, 0]])


def test_unnamed_vins_mono_id_encodes_camera() -> None:
    # feature_id * n_cams + camera with n_cams = 2: 14 -> (7, cam0), 15 -> (7, cam1)
    msg = cloud([("", [14, 15, 4]), ("", [1, 2, 3]), ("", [4, 5, 6]), ("", [0, 0, 0]),
                 ("", [0, 0, 0])], POINTS)
    parsed = m.features_from_msg(msg, n_cams=2)
    np.testing.assert_array_equal(parsed.frame.ids, [7, 7, 2])
    np.testing.assert_array_equal(parsed.frame.camera_ids, [0, 1, 0])


def test_unnamed_vins_fusion_layout() -> None:
    msg = cloud([("", [7, 7, 8]), ("", [0, 1, 0]), ("", [1, 2, 3]), ("", [4, 5, 6]),
                 ("", [0, 0, 0]), ("", [0, 0, 0])], POINTS)
    parsed = m.features_from_msg(msg)
    np.testing.assert_array_equal(parsed.frame.ids, [7, 7, 8])
    np.testing.assert_array_equal(parsed.frame.camera_ids, [0, 1, 0])
    np.testing.assert_array_equal(parsed.uv, [[1, 4], [2, 5], [3, 6]])


def test_empty_cloud_is_an_empty_frame() -> None:
    parsed = m.features_from_msg(cloud([], []))
    assert len(parsed.frame) == 0 and parsed.dropped == 0
    parsed = m.features_from_msg(cloud([("id", []), ("u", []), ("v", [])], []))
    assert len(parsed.frame) == 0


@pytest.mark.parametrize("channels, reason", [
    ([("id", [1, 2])], "channel 'id' has 2 values for 3 points"),
    ([("", [1, 2, 3]), ("", [1, 2])], "channel #1 has 2 values for 3 points"),
    ([("u", [1, 2, 3]), ("v", [1, 2, 3])], "no 'id' channel"),
    ([("id", [1, 2, 3]), ("u", [1, 2, 3])], "channel 'u' without 'v'"),
    ([("id", [1, 2, 3]), ("id", [1, 2, 3])], "channel 'id' appears twice"),
    ([], "no channels"),
    ([("", [1, 2, 3])] * 4, "4 unnamed channels; expected 5 (VINS-Mono"),
])
def test_malformed_layouts(channels: list, reason: str) -> None:
    with pytest.raises(m.MessageError) as error:
        m.features_from_msg(cloud(channels, POINTS))
    assert reason in str(error.value)
    assert "\n" not in str(error.value)


def test_unusable_features_are_dropped_and_counted() -> None:
    points = [(0.1, 0.2), (np.nan, 0.0), (0.3, np.inf), (0.0, 0.0), (0.5, 0.5), (0.6, 0.6),
              (0.7, 0.7)]
    ids = [1, 2, 3, -4, 5.5, 1, 6]      # -4 negative, 5.5 fractional, second 1 duplicate
    u = [1, 2, 3, 4, 5, 6, np.nan]      # a NaN pixel makes the feature unusable too
    msg = cloud([("id", ids), ("u", u), ("v", [0] * 7)], points)
    parsed = m.features_from_msg(msg)
    np.testing.assert_array_equal(parsed.frame.ids, [1])
    np.testing.assert_allclose(parsed.frame.xy, [[0.1, 0.2]], rtol=1e-6)
    assert parsed.dropped == 6


def test_fractional_encoded_id_is_dropped_not_rounded() -> None:
    msg = cloud([("", [2.5, 4, 6]), ("", [1, 2, 3]), ("", [4, 5, 6]), ("", [0, 0, 0]),
                 ("", [0, 0, 0])], POINTS)
    parsed = m.features_from_msg(msg, n_cams=2)
    np.testing.assert_array_equal(parsed.frame.ids, [2, 3])
    assert parsed.dropped == 1


def test_pose_stamped_round_trip() -> None:
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q /= np.linalg.norm(q)
    msg = cdr_round_trip(m.pose_stamped_msg(TYPES, T_NS, np.array([1.0, 2.0, 3.0]), q))
    pose = m.posestamped_to_pose(msg)
    assert pose.t_ns == T_NS and pose.frame_id == "world"
    np.testing.assert_array_equal(pose.position, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(pose.quat_xyzw, q)


def test_tf_static_round_trip() -> None:
    T_BC = Config().T_BC
    msg = cdr_round_trip(m.tf_static_msg(TYPES, T_BC, T_NS))
    (tf,) = m.transforms_from_msg(msg)
    assert (tf.parent, tf.child, tf.t_ns) == ("imu0", "cam0", T_NS)
    np.testing.assert_allclose(tf.T_parent_child, T_BC, atol=1e-6)  # T_BC is 6-digit orthonormal


@pytest.mark.parametrize("model, coefficients, ros_name", [
    ("radtan", None, "plumb_bob"), ("equidistant", (0.01, -0.02, 0.003, 0.0), "equidistant")])
def test_camera_info_round_trip(model: str, coefficients: tuple | None, ros_name: str) -> None:
    base = CameraModel.from_config(Config())
    camera = CameraModel(base.K, model, base.coefficients if coefficients is None
                         else coefficients, base.resolution)
    msg = cdr_round_trip(m.camera_info_msg(TYPES, camera, T_NS))
    assert msg.distortion_model == ros_name and (msg.width, msg.height) == (752, 480)
    assert len(msg.d) == (5 if ros_name == "plumb_bob" else 4)
    back = m.camera_from_info(msg)
    assert back.distortion_model == model
    np.testing.assert_array_equal(back.K, camera.K)
    np.testing.assert_array_equal(back.coefficients, camera.coefficients)


def test_camera_info_with_unsupported_terms() -> None:
    msg = m.camera_info_msg(TYPES, CameraModel.from_config(Config()), T_NS)
    msg.d = np.array([0.1, 0.0, 0.0, 0.0, 0.05])
    with pytest.raises(m.MessageError, match="only k1 k2 p1 p2"):
        m.camera_from_info(msg)


def test_odometry_round_trip() -> None:
    R = so3_exp(np.array([0.1, -0.3, 1.2]))
    est = NavEstimate(t_ns=T_NS, R_WB=R, p_WB=np.array([1.0, -2.0, 0.5]),
                      v_W=np.array([0.3, 0.2, -0.1]), bias_acc=np.zeros(3),
                      bias_gyro=np.zeros(3), pose_cov=np.eye(6), vel_cov=np.eye(3),
                      omega_B=np.array([0.01, 0.02, -0.5]))
    pose_cov = np.arange(36.0).reshape(6, 6)
    twist_cov = np.diag(np.arange(1.0, 7.0))
    msg = cdr_round_trip(m.odometry_msg(TYPES, est, pose_cov, twist_cov))
    odom = m.odometry_from_msg(msg)
    assert (odom.t_ns, odom.frame_id, odom.child_frame_id) == (T_NS, "odom", "base_link")
    assert msg.pose.covariance[1] == 1.0 and msg.pose.covariance[6] == 6.0  # row-major
    np.testing.assert_array_equal(odom.pose_cov, pose_cov)
    np.testing.assert_array_equal(odom.twist_cov, twist_cov)
    np.testing.assert_allclose(quat_to_rot(odom.quat_xyzw), R, atol=1e-12)
    np.testing.assert_allclose(odom.linear, R.T @ est.v_W)
    np.testing.assert_array_equal(odom.angular, est.omega_B)
