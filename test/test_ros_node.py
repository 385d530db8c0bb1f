"""The rclpy node itself (ROS 2 Jazzy only): descriptors as declared, start-up refusal of
bad parameters naming them, run-time parameter changes. Skipped where rclpy is absent."""
import os

import pytest

rclpy = pytest.importorskip(
    "rclpy", reason="rclpy is not installed (ROS 2 Jazzy needed); the node's launch test "
                    "runs under colcon test")

from rclpy.parameter import Parameter  # noqa: E402

from vio_backend.core.config import ConfigError  # noqa: E402
from vio_backend.ros.node import EXIT_BAD_CONFIGURATION, VioNode, main  # noqa: E402

DOMAIN_ID = int(os.environ.get("VIO_NODE_TEST_DOMAIN_ID", 140 + os.getpid() % 50))


@pytest.fixture
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def test_parameters_are_declared_with_descriptors(context):
    node = VioNode(context=context)
    try:
        d = node.describe_parameter("imu.gyroscope_noise_density")
        assert d.description and d.read_only
        assert d.floating_point_range[0].from_value == 0.0
        assert node.describe_parameter("tracks.max_features").integer_range[0].to_value == 2000
        assert node.describe_parameter("backend").additional_constraints == \
            "One of: isam2, fixed_lag."
        assert node.has_parameter("use_sim_time")
        assert node.set_parameters([Parameter("frames.publish_tf", value=False)])[0].successful
        assert not node.set_parameters([Parameter("imu.gravity", value=9.7)])[0].successful
        assert not node.set_parameters([Parameter("node.path_max_poses", value=-3)])[0].successful
    finally:
        node.destroy_node()


@pytest.mark.parametrize("name, value, text", [
    ("imu.accelerometer_noise_density", -1.0, "imu.accelerometer_noise_density"),
    ("backend", "ekf", "unknown value 'ekf'"),
    ("camera.T_BC", [2.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0], "orthonormal"),
    ("camera.intrinsics", [0.0, 0.0, 367.0, 248.0], "focal lengths"),
])
def test_bad_parameters_refuse_to_start(context, name, value, text):
    value = [float(v) for v in value] if isinstance(value, list) else value
    with pytest.raises(ConfigError) as err:
        VioNode(context=context, parameter_overrides=[Parameter(name, value=value)])
    assert err.value.name == name
    assert text in str(err.value)


def test_main_exits_non_zero_on_bad_configuration():
    code = main(["vio_node", "--ros-args", "-p", "backend:=ekf", "-p",
                 "use_sim_time:=false", "--log-level", "fatal"])
    assert code == EXIT_BAD_CONFIGURATION


@pytest.mark.parametrize("count, topics", [
    (1, {"/cam0/camera_info"}), (2, {"/cam0/camera_info", "/cam1/camera_info"})])
def test_camera_info_subscriptions_follow_the_rig(context, count, topics):
    """With raw pixels the node subscribes each camera's camera_info (relative names,
    resolved here without a namespace); without raw pixels none."""
    for raw, expected in ((True, topics), (False, set())):
        node = VioNode(context=context, parameter_overrides=[
            Parameter("cameras.count", value=count), Parameter("features.raw_pixels", value=raw)])
        try:
            subscribed = {s.topic_name for s in node.subscriptions}
            assert {"/imu0", "/cam0/features"} <= subscribed
            assert {t for t in subscribed if t.endswith("camera_info")} == expected
        finally:
            node.destroy_node()
