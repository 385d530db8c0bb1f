"""Launch test of the ROS 2 node on the bundled bag (ROS 2 Jazzy, run by ``colcon test``).

The package's launch file starts ``vio_bag_player`` on ``bags/mh01_features`` (real time,
/clock) and ``vio_node`` with ``use_sim_time``, on a ROS domain of its own. The test
collects /vio/odometry and /diagnostics until the player has finished and the node has
gone quiet, then checks: odometry was published with finite covariance; the number of
keyframes is within 10 % of the offline replay's (``vio_backend.replay.run_replay`` on the
same bag, computed here); the SE(3)-aligned ATE against the bag's /groundtruth is at most
0.2 m and so is the aligned final position error; and every process exits cleanly.

Where rclpy or launch_testing is absent (no ROS 2), the module is skipped with that reason.
"""
import os
import tempfile
import threading
import time
import unittest
from pathlib import Path

import pytest

REASON = ("rclpy is not installed (ROS 2 Jazzy needed); the node's launch test runs "
          "under colcon test")
rclpy = pytest.importorskip("rclpy", reason=REASON)
pytest.importorskip("launch_testing", reason=REASON)

import launch  # noqa: E402
import launch_testing.actions  # noqa: E402
import launch_testing.asserts  # noqa: E402
import numpy as np  # noqa: E402
from ament_index_python.packages import get_package_share_directory  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from launch.actions import IncludeLaunchDescription, SetEnvironmentVariable  # noqa: E402
from launch.launch_description_sources import PythonLaunchDescriptionSource  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402

from vio_backend.core.config import load_config  # noqa: E402
from vio_backend.eval.metrics import ate  # noqa: E402
from vio_backend.io.bag import read_messages  # noqa: E402
from vio_backend.io.groundtruth import Trajectory  # noqa: E402
from vio_backend.io.messages import (diagnostics_from_msg, odometry_from_msg,  # noqa: E402
                                     posestamped_to_pose)
from vio_backend.replay import run_replay  # noqa: E402

BAG = Path(__file__).resolve().parents[1] / "bags" / "mh01_features"
BAG_DURATION_S = 76.0
# A domain of its own (overridable), so parallel test runs on one host do not meet.
DOMAIN_ID = int(os.environ.get("VIO_LAUNCH_TEST_DOMAIN_ID", 40 + os.getpid() % 50))
RATE = float(os.environ.get("VIO_LAUNCH_TEST_RATE", "1.0"))
QUIET_S = 5.0         # the node is done when no odometry came for this long
KEYFRAME_TOLERANCE = 0.10
ATE_BOUND_M = 0.2


@pytest.mark.launch_test
def generate_test_description():
    launch_file = os.path.join(get_package_share_directory("vio_backend"), "launch",
                               "vio_backend.launch.py")
    return launch.LaunchDescription([
        SetEnvironmentVariable("ROS_DOMAIN_ID", str(DOMAIN_ID)),
        IncludeLaunchDescription(
            PythonLaunchDescriptionSource(launch_file),
            # the test waits for the node to go quiet after the player has finished, and
            # launch_testing fails a launch that ends before its tests do
            launch_arguments={"bag": str(BAG), "rate": str(RATE), "use_sim_time": "true",
                              "exit_on_bag_end": "false"}.items()),
        launch_testing.actions.ReadyToTest(),
    ])


class TestNodeOnBundledBag(unittest.TestCase):

    @classmethod
    def setUpClass(cls):
        cls.context = rclpy.Context()
        rclpy.init(context=cls.context, domain_id=DOMAIN_ID)
        cls.node = rclpy.create_node("vio_launch_test", context=cls.context)

    @classmethod
    def tearDownClass(cls):
        cls.node.destroy_node()
        rclpy.shutdown(context=cls.context)

    def collect(self, proc_info):
        odometry, diagnostics = [], []
        self.node.create_subscription(Odometry, "/vio/odometry", odometry.append,
                                      QoSProfile(depth=1000))
        self.node.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, 10)
        executor = SingleThreadedExecutor(context=self.context)
        executor.add_node(self.node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        try:
            proc_info.assertWaitForShutdown(process="vio_bag_player",
                                            timeout=BAG_DURATION_S / RATE + 120)
            self.assertEqual(proc_info["vio_bag_player"].returncode, 0)
            count, changed = len(odometry), time.monotonic()
            while time.monotonic() - changed < QUIET_S:
                time.sleep(0.2)
                if len(odometry) != count:
                    count, changed = len(odometry), time.monotonic()
            time.sleep(1.5)  # one more diagnostics report
        finally:
            executor.shutdown()
            spinner.join(timeout=5.0)
        return odometry, diagnostics

    def test_odometry_matches_the_offline_replay_and_the_ground_truth(self, proc_info):
        odometry, diagnostics = self.collect(proc_info)
        readings = [odometry_from_msg(msg) for msg in odometry]
        self.assertGreater(len(readings), 50, "the node published (almost) no odometry")
        for r in readings:
            self.assertEqual((r.frame_id, r.child_frame_id), ("odom", "base_link"))
            self.assertTrue(np.all(np.isfinite(r.pose_cov)) and np.all(np.isfinite(r.twist_cov)))
            self.assertTrue(np.all(np.diag(r.pose_cov) > 0))

        with tempfile.TemporaryDirectory() as out:
            offline = run_replay(BAG, Path(out), load_config(), stream=None)
        self.assertIsNone(offline.error)
        expected = len(offline.outputs)
        self.assertLessEqual(abs(len(readings) - expected), KEYFRAME_TOLERANCE * expected,
                             f"{len(readings)} keyframes from the node, {expected} offline")

        gt = [posestamped_to_pose(msg) for _, _, _, msg in read_messages(BAG, ["/groundtruth"])]
        reference = Trajectory(np.array([g.t_ns for g in gt], dtype=np.int64),
                               np.array([g.position for g in gt]),
                               np.array([g.quat_xyzw for g in gt]))
        estimate = Trajectory(np.array([r.t_ns for r in readings], dtype=np.int64),
                              np.array([r.position for r in readings]),
                              np.array([r.quat_xyzw for r in readings]))
        result = ate(estimate, reference)
        self.assertLessEqual(result.rmse_m, ATE_BOUND_M)
        final_error = np.linalg.norm(result.positions[-1] - result.ref_positions[-1])
        self.assertLessEqual(final_error, ATE_BOUND_M)

        self.assertTrue(diagnostics, "no /diagnostics received")
        values = dict(diagnostics_from_msg(diagnostics[-1])[0].values)
        self.assertEqual(values["state"], "tracking")
        imu_messages = int(values["imu_messages"])
        self.assertGreater(imu_messages, 0.95 * 200 * BAG_DURATION_S)
        self.assertLessEqual(int(values["imu_samples_missing"]), 0.01 * imu_messages)


@launch_testing.post_shutdown_test()
class TestCleanExit(unittest.TestCase):

    def test_exit_codes(self, proc_info):
        launch_testing.asserts.assertExitCodes(proc_info)
