"""``ros2 run vio_backend vio_node``: the estimator as a ROS 2 Jazzy node.

A thin rclpy shell: every decision (what to publish, with which stamp, frames and
covariance, what diagnostics say, how deep the queues are, how parameters are described
and validated) lives in ROS-free modules tested without ROS (``logic``, ``parameters``,
``rclpy_types``). This file declares, subscribes, publishes and spins.

Threading, queues, and why no IMU sample is lost during a solve
---------------------------------------------------------------
GTSAM's Python wrapper holds the GIL while ``ISAM2.update`` (or the fixed-lag smoother)
runs, so during a keyframe solve no Python code in this process runs at all: no callback,
and no other Python thread either (a MultiThreadedExecutor would not help). Messages that
arrive meanwhile are not lost, because Python is not what receives them: the middleware
(DDS, C++ threads that never take the GIL) stores them in each subscription's history,
and a KEEP_LAST history of depth N keeps the newest N. So the node runs one
SingleThreadedExecutor (callbacks one at a time, in arrival order, no locks) and sizes
the history of the input subscriptions to hold every IMU sample of the longest solve it
must bridge::

    depth = ceil(imu.rate_hz * node.max_solve_s * node.queue_margin)   # 200 * 2 s * 2 = 800

(``parameters.input_queue_depth``). After a solve the executor drains the backlog at
callback speed, well above 200 Hz. Solves are kept short by ``tracks.max_features``
(the cost of a solve grows with it) and, for long runs, by the fixed-lag backend.
Whether no sample was lost is measured rather than assumed: every stamp gap longer than
1.5 IMU periods in the received stream is counted as missing samples, and the count is
published in diagnostics (with the middleware's own message-lost events).

The alternative, a separate estimator process fed through a pipe, was not taken: that
process still cannot read its input while it solves (the same queue must exist, only in
another place), the IMU-rate odometry and TF need the newest state back from it, and every
message would be serialized once more. What it buys is a ROS process that stays responsive
during a solve, which a 1 Hz diagnostics timer and a reset service do not need.

Topics (relative names, so ``namespace`` and remapping apply): subscribes ``imu0``
(sensor_msgs/Imu) and ``cam0/features`` (sensor_msgs/PointCloud) with best-effort QoS,
which matches reliable and best-effort publishers alike, and ``cam0/camera_info`` (with
``cameras.count`` 2 also ``cam1/camera_info``, for cam1's rows) when raw-pixel tracks are
undistorted with it; publishes ``vio/odometry`` (keyframes),
``vio/imu_odometry`` (every IMU sample), ``vio/path``, ``/tf`` (odom -> base_link, at IMU
rate), ``/tf_static`` (base_link -> imu frame, identity: base_link is the IMU frame; EuRoC's
IMU has x pointing up, so base_link does too) and ``/diagnostics`` (1 Hz of wall time, so it
reports even while no data arrives); serves ``~/reset`` (std_srvs/Trigger).
"""
from __future__ import annotations

import time
from typing import Any, Callable

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_policy_name_from_kind)
from sensor_msgs.msg import CameraInfo, Imu, PointCloud
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage

from ..core.config import NODE_NAME, Config, ConfigError
from .logic import NodeLogic, Publications
from .parameters import Declaration, config_from_parameters, declarations, unknown_parameters
from .rclpy_types import RclpyTypes
from .shutdown import terminate_as_interrupt

EXIT_BAD_CONFIGURATION = 2
DIAGNOSTICS_PERIOD_S = 1.0
OUTPUT_QOS = QoSProfile(depth=100)  # reliable, volatile
LATCHED_QOS = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def descriptor(declaration: Declaration) -> ParameterDescriptor:
    """The ParameterDescriptor of one declaration (the type follows the default value)."""
    d = declaration
    desc = ParameterDescriptor(description=d.description, read_only=d.read_only,
                               additional_constraints=d.additional_constraints)
    if d.float_range is not None:
        desc.floating_point_range = [FloatingPointRange(from_value=d.float_range[0],
                                                        to_value=d.float_range[1], step=0.0)]
    if d.integer_range is not None:
        desc.integer_range = [IntegerRange(from_value=d.integer_range[0],
                                           to_value=d.integer_range[1], step=1)]
    return desc


class VioNode(Node):
    """Raises ConfigError (naming the parameter) when the parameters cannot be run with."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        try:
            cfg = self._declare_parameters()
        except ConfigError:
            self.destroy_node()
            raise
        self.logic = NodeLogic(cfg, RclpyTypes(), warn=self.get_logger().warning)

        sensor_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.logic.queue_depth,
                                reliability=ReliabilityPolicy.BEST_EFFORT,
                                durability=DurabilityPolicy.VOLATILE)
        self._subscribe(Imu, "imu0", self._on_imu, sensor_qos)
        self._subscribe(PointCloud, "cam0/features", self._on_features, sensor_qos)
        # cam0/camera_info, and cam1/camera_info for a stereo rig, each routed to its camera
        info_qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
        for topic, camera in self.logic.camera_info_subscriptions():
            self._subscribe(CameraInfo, topic, self._camera_info_callback(camera), info_qos)

        self.odometry_pub = self.create_publisher(Odometry, "vio/odometry", OUTPUT_QOS)
        self.imu_odometry_pub = self.create_publisher(Odometry, "vio/imu_odometry", OUTPUT_QOS)
        self.path_pub = self.create_publisher(Path, "vio/path", LATCHED_QOS)
        self.tf_pub = self.create_publisher(TFMessage, "/tf", OUTPUT_QOS)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        static = self.logic.static_transforms()
        if static is not None:
            self.tf_static_pub = self.create_publisher(TFMessage, "/tf_static", LATCHED_QOS)
            self.tf_static_pub.publish(static)

        self.create_service(Trigger, "~/reset", self._on_reset)
        # Steady (wall) time: diagnostics keep coming while no data (and no /clock) arrives.
        self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f"backend {cfg['backend']}, input queue depth {self.logic.queue_depth} "
            f"({cfg['imu.rate_hz']:.0f} Hz x {cfg['node.max_solve_s']} s x "
            f"{cfg['node.queue_margin']}), cameras {cfg['cameras.count']}, raw pixels "
            f"{cfg['features.raw_pixels']}")

    # ------------------------------------------------------------------ parameters
    def _declare_parameters(self) -> Config:
        values = {}
        for d in declarations():
            try:
                values[d.name] = self.declare_parameter(d.name, d.default, descriptor(d)).value
            except ParameterException as exc:  # wrong type or out of range, from rclpy
                raise ConfigError(d.name, str(exc)) from None
        # rclpy silently ignores overrides of undeclared parameters; a typo in a parameter
        # file would go unnoticed. The overrides are only kept in a private attribute.
        unknown = unknown_parameters(getattr(self, "_parameter_overrides", {}))
        if unknown:
            self.get_logger().warning("ignoring parameters vio_backend does not have: "
                                      + ", ".join(unknown))
        return config_from_parameters(values)

    def _on_set_parameters(self, parameters: list) -> SetParametersResult:
        reason = self.logic.apply_parameters({p.name: p.value for p in parameters})
        return SetParametersResult(successful=reason is None, reason=reason or "")

    # ------------------------------------------------------------------ inputs
    def _subscribe(self, msg_type: Any, topic: str, callback: Callable[[Any], Any],
                   qos: QoSProfile) -> None:
        def incompatible(event: Any) -> None:
            policy = qos_policy_name_from_kind(event.last_policy_kind)
            self.get_logger().error(self.logic.on_incompatible_qos(topic, policy))

        def lost(event: Any) -> None:
            self.get_logger().warning(self.logic.on_message_lost(topic, event.total_count_change),
                                      throttle_duration_sec=5.0)

        try:
            self.create_subscription(msg_type, topic, callback, qos, event_callbacks=(
                SubscriptionEventCallbacks(incompatible_qos=incompatible, message_lost=lost)))
        except UnsupportedEventTypeError:  # a middleware without message-lost events
            self.create_subscription(msg_type, topic, callback, qos, event_callbacks=(
                SubscriptionEventCallbacks(incompatible_qos=incompatible)))

    def _on_imu(self, msg: Imu) -> None:
        self._publish(self.logic.on_imu(msg, self.get_clock().now().nanoseconds))

    def _on_features(self, msg: PointCloud) -> None:
        self._publish(self.logic.on_features(msg, self.get_clock().now().nanoseconds))

    def _camera_info_callback(self, camera: int) -> Callable[[CameraInfo], None]:
        def on_camera_info(msg: CameraInfo) -> None:
            self.logic.on_camera_info(msg, camera)
        return on_camera_info

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.get_logger().warning("reset requested: the estimator starts again from rest or motion")
        self._publish(self.logic.reset("reset requested via ~/reset"))
        response.success = True
        response.message = "estimator reset; waiting for rest or motion"
        return response

    # ------------------------------------------------------------------ outputs
    def _publish(self, pubs: Publications) -> None:
        for odometry in pubs.odometry:
            self.odometry_pub.publish(odometry)
        if pubs.imu_odometry is not None:
            self.imu_odometry_pub.publish(pubs.imu_odometry)
        if pubs.tf is not None:
            self.tf_pub.publish(pubs.tf)
        if pubs.path is not None:
            self.path_pub.publish(pubs.path)

    def _publish_diagnostics(self) -> None:
        # before any data the node clock stamps the report; under simulated time that
        # clock reads zero until /clock arrives, and a zero stamp says nothing: wall time
        now_ns = self.get_clock().now().nanoseconds or time.time_ns()
        self.diagnostics_pub.publish(self.logic.diagnostics(now_ns))


def main(args: list[str] | None = None) -> int:
    """Exit code 0 after Ctrl-C, SIGTERM or shutdown (also during start-up), 2 when the
    configuration is refused."""
    terminate_as_interrupt()  # before rclpy.init, so that rclpy's handler chains to it
    rclpy.init(args=args)
    node: VioNode | None = None
    executor: SingleThreadedExecutor | None = None
    try:
        node = VioNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except ConfigError as exc:  # the node destroyed itself
        get_logger(NODE_NAME).fatal(f"refusing to start: {exc}")
        return EXIT_BAD_CONFIGURATION
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
