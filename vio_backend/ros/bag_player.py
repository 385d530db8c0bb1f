"""``ros2 run vio_backend vio_bag_player --ros-args -p bag:=DIR``: play a bag with rosbags.

Publishes every topic of a rosbag2 (MCAP or sqlite3) or ROS 1 bag, in header-stamp order,
paced by the stamps at ``rate`` (1.0 = real time), and /clock before each newer stamp, so
nodes with ``use_sim_time`` follow the bag's time. No rosbag2 is needed: launch tests and
users play the bundled bag with the same code that replays it offline. Messages are
deserialized by rosbags and copied into rclpy's classes by ``convert.convert``.

Bag topics are published relative to the player's namespace (exactly the bag's names when
it has none), /tf_static latched (transient local) so late subscribers still get the
extrinsic. Before playing, the player waits up to ``wait_timeout_s`` until the topics in
``wait_for`` have a subscriber, so a node that starts slower misses nothing. It exits 0 at
the end of the bag, 2 when the bag cannot be opened, 1 when it breaks part-way.
"""
from __future__ import annotations

import time

import rclpy
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile

from ..io.bag import BagError, bag_summary, read_messages
from ..io.messages import clock_msg
from .convert import convert
from .playback import Schedule, is_latched, publish_name
from .rclpy_types import RclpyTypes

EXIT_UNUSABLE = 2
EXIT_PARTIAL = 1
DATA_QOS = QoSProfile(depth=100)  # reliable: best-effort subscribers match it too
SETTLE_S = 0.5  # after discovery, before the first message; and after the last one


def _declare(node: Node) -> tuple[str, float, list[str], float]:
    def ro(description: str, **kw) -> ParameterDescriptor:
        return ParameterDescriptor(description=description, read_only=True, **kw)

    bag = node.declare_parameter("bag", "", ro("rosbag2 directory (or .mcap, .db3, ROS 1 "
                                               ".bag file) to play")).value
    rate = node.declare_parameter("rate", 1.0, ro(
        "Playback speed: 1.0 is real time, 2.0 twice as fast.",
        floating_point_range=[FloatingPointRange(from_value=0.01, to_value=100.0)])).value
    wait_for = node.declare_parameter("wait_for", ["/imu0", "/cam0/features"], ro(
        "Bag topics that must have a subscriber before playing starts.")).value
    timeout = node.declare_parameter("wait_timeout_s", 10.0, ro(
        "Longest wait for those subscribers [s]; 0 starts at once.",
        floating_point_range=[FloatingPointRange(from_value=0.0, to_value=3600.0)])).value
    return str(bag), float(rate), [str(t) for t in wait_for], float(timeout)


def _wait_for_subscribers(node: Node, publishers: dict, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while any(p.get_subscription_count() == 0 for p in publishers.values()):
        if time.monotonic() >= deadline:
            missing = [t for t, p in publishers.items() if p.get_subscription_count() == 0]
            if timeout_s > 0:
                node.get_logger().warning("no subscriber yet on " + ", ".join(missing)
                                          + "; playing anyway")
            return
        time.sleep(0.05)
    time.sleep(SETTLE_S)


def play(node: Node) -> int:
    log = node.get_logger()
    bag, rate, wait_for, timeout_s = _declare(node)
    if not bag:
        log.fatal("parameter 'bag' is empty: pass -p bag:=<rosbag2 directory>")
        return EXIT_UNUSABLE
    try:
        summary = bag_summary(bag)
    except BagError as exc:
        log.fatal(str(exc))
        return EXIT_UNUSABLE
    types = RclpyTypes()
    publishers = {}
    for topic, info in sorted(summary.topics.items()):
        try:
            msg_class = types.cls(info.msgtype)
        except LookupError as exc:
            log.warning(f"{topic} is not played: {exc}")
            continue
        qos = (QoSProfile(depth=max(1, info.count), durability=DurabilityPolicy.TRANSIENT_LOCAL)
               if is_latched(topic) else DATA_QOS)
        publishers[topic] = node.create_publisher(msg_class, publish_name(topic), qos)
    if not publishers:
        log.fatal(f"{bag}: no topic with an installed message type")
        return EXIT_UNUSABLE
    clock = node.create_publisher(types.cls("rosgraph_msgs/msg/Clock"), "/clock", 10)
    _wait_for_subscribers(node, {t: publishers[t] for t in wait_for if t in publishers},
                          timeout_s)
    log.info(f"playing {bag}: {summary.duration_s:.1f} s, {summary.message_count} messages, "
             f"rate {rate}")
    start = time.monotonic()
    try:
        for due in Schedule(rate)(read_messages(bag, list(publishers))):
            delay = start + due.wall_offset_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if due.publish_clock:
                clock.publish(clock_msg(types, due.t_ns))
            publishers[due.topic].publish(convert(due.msg, types))
    except BagError as exc:
        log.error(f"stopped part-way: {exc}")
        return EXIT_PARTIAL
    time.sleep(SETTLE_S)  # let the middleware hand out the last messages
    log.info(f"end of bag after {time.monotonic() - start:.1f} s")
    return 0


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    node = Node("vio_bag_player")
    try:
        return play(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    raise SystemExit(main())
