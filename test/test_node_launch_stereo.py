"""Launch test of the ``stereo`` launch argument (ROS 2 Jazzy, run by ``colcon test``).

Two nodes from the package's launch file, each in a namespace of its own, on a ROS domain
of its own: ``stereo_default`` with ``stereo:=true`` and no ``config`` (so the installed
config/euroc_stereo.yaml), and ``stereo_raw`` with ``stereo:=true`` and a copy of that
file with ``features.raw_pixels`` on. The test checks that the first node runs with
``cameras.count`` 2 (its parameter service), that the second subscribes both cameras'
camera_info topics in its namespace (the graph), and that every process exits cleanly.
No bag is played: this is about wiring, not estimation (``test_node_launch.py`` is).

Where rclpy or launch_testing is absent (no ROS 2), the module is skipped with that reason.
"""
import os
import tempfile
import time
import unittest

import pytest

REASON = ("rclpy is not installed (ROS 2 Jazzy needed); the node's launch test runs "
          "under colcon test")
rclpy = pytest.importorskip("rclpy", reason=REASON)
pytest.importorskip("launch_testing", reason=REASON)

import launch  # noqa: E402
import launch_testing.actions  # noqa: E402
import launch_testing.asserts  # noqa: E402
import yaml  # noqa: E402
from ament_index_python.packages import get_package_share_directory  # noqa: E402
from launch.actions import IncludeLaunchDescription, SetEnvironmentVariable  # noqa: E402
from launch.launch_description_sources import PythonLaunchDescriptionSource  # noqa: E402
from rcl_interfaces.srv import GetParameters  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

# 90-101: beside test_node_launch.py's 40-89, and within the 0-101 ROS advises on Linux
DOMAIN_ID = int(os.environ.get("VIO_STEREO_LAUNCH_TEST_DOMAIN_ID", 90 + os.getpid() % 12))
DEFAULT_NS, RAW_NS = "stereo_default", "stereo_raw"
WAIT_S = 30.0


def raw_stereo_config(share: str) -> str:
    """A copy of the package's stereo configuration with raw pixels (so camera_info is
    subscribed); the file is left for the OS to clean up with the temporary directory."""
    with open(os.path.join(share, "config", "euroc_stereo.yaml")) as handle:
        doc = yaml.safe_load(handle)
    doc["vio_backend"]["ros__parameters"].setdefault("features", {})["raw_pixels"] = True
    handle = tempfile.NamedTemporaryFile("w", suffix=".yaml", prefix="vio_stereo_raw_",
                                         delete=False)
    with handle:
        yaml.safe_dump(doc, handle)
    return handle.name


@pytest.mark.launch_test
def generate_test_description():
    share = get_package_share_directory("vio_backend")
    launch_file = os.path.join(share, "launch", "vio_backend.launch.py")

    def include(arguments):
        return IncludeLaunchDescription(PythonLaunchDescriptionSource(launch_file),
                                        launch_arguments=arguments.items())

    return launch.LaunchDescription([
        SetEnvironmentVariable("ROS_DOMAIN_ID", str(DOMAIN_ID)),
        include({"stereo": "true", "namespace": DEFAULT_NS}),
        include({"stereo": "true", "namespace": RAW_NS, "config": raw_stereo_config(share)}),
        launch_testing.actions.ReadyToTest(),
    ])


class TestStereoLaunch(unittest.TestCase):

    @classmethod
    def setUpClass(cls):
        cls.context = rclpy.Context()
        rclpy.init(context=cls.context, domain_id=DOMAIN_ID)
        cls.node = rclpy.create_node("vio_stereo_launch_test", context=cls.context)
        cls.executor = SingleThreadedExecutor(context=cls.context)
        cls.executor.add_node(cls.node)

    @classmethod
    def tearDownClass(cls):
        cls.executor.shutdown()
        cls.node.destroy_node()
        rclpy.shutdown(context=cls.context)

    def test_stereo_selects_the_stereo_configuration(self):
        client = self.node.create_client(GetParameters,
                                         f"/{DEFAULT_NS}/vio_backend/get_parameters")
        self.assertTrue(client.wait_for_service(timeout_sec=WAIT_S),
                        "the stereo node's parameter service did not appear")
        future = client.call_async(GetParameters.Request(names=["cameras.count",
                                                                "features.raw_pixels"]))
        self.executor.spin_until_future_complete(future, timeout_sec=WAIT_S)
        self.assertTrue(future.done(), "no answer from the parameter service")
        count, raw = future.result().values
        self.assertEqual(count.integer_value, 2)
        self.assertFalse(raw.bool_value)
        # without raw pixels no camera_info is needed, so none is subscribed
        self.assertEqual(self.subscribers(f"/{DEFAULT_NS}/cam1/camera_info", wait_s=2.0), [])

    def test_a_raw_pixel_stereo_node_subscribes_both_camera_infos(self):
        for camera in (0, 1):
            topic = f"/{RAW_NS}/cam{camera}/camera_info"
            found = self.subscribers(topic, wait_s=WAIT_S)
            self.assertEqual([(e.node_namespace, e.node_name) for e in found],
                             [(f"/{RAW_NS}", "vio_backend")], f"subscribers of {topic}")
            self.assertEqual(found[0].topic_type, "sensor_msgs/msg/CameraInfo")

    def subscribers(self, topic, wait_s):
        """The subscriptions on ``topic`` seen in the graph, waiting up to ``wait_s``."""
        deadline = time.monotonic() + wait_s
        while True:
            found = self.node.get_subscriptions_info_by_topic(topic)
            if found or time.monotonic() >= deadline:
                return found
            time.sleep(0.2)


@launch_testing.post_shutdown_test()
class TestCleanExit(unittest.TestCase):

    def test_exit_codes(self, proc_info):
        launch_testing.asserts.assertExitCodes(proc_info)
