"""Launch the VIO backend node, optionally with a bag played through the package's player.

    ros2 launch vio_backend vio_backend.launch.py                        # live topics
    ros2 launch vio_backend vio_backend.launch.py bag:=/path/to/bag      # play a bag
    ros2 launch vio_backend vio_backend.launch.py config:=my.yaml backend:=fixed_lag \
        namespace:=drone1 use_sim_time:=true
    ros2 launch vio_backend vio_backend.launch.py stereo:=true          # EuRoC stereo rig

Arguments: ``config`` (parameter file; default: the installed share/vio_backend/config/
euroc.yaml, or euroc_stereo.yaml with ``stereo``), ``stereo`` (default false; true uses
both cameras of the rig: without ``config`` it selects config/euroc_stereo.yaml, with a
``config`` of your own that file must set ``cameras.count: 2``, else the launch refuses),
``use_sim_time``, ``namespace``, ``backend`` (overrides the file's; empty keeps it), ``bag``
(a rosbag2 directory: starts vio_bag_player, which publishes /clock, and runs the node with
use_sim_time true), ``rate`` (playback speed) and ``exit_on_bag_end`` (with ``bag``: when
the player exits, at the end of the bag or on an error, the whole launch shuts down, the
node with it; default true, false keeps the node running).

The parameter file is read here and handed to the node as parameters of the node itself,
so its ``vio_backend: ros__parameters:`` block applies in any namespace (a file keyed by
node name alone would not match a namespaced node).
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import (DeclareLaunchArgument, EmitEvent, OpaqueFunction,
                            RegisterEventHandler)
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from vio_backend.core.config import parameters_from_yaml

TRUE = ("true", "1", "yes", "on")
CONFIGS = {False: "euroc.yaml", True: "euroc_stereo.yaml"}  # the default of each rig


def _setup(context, *args, **kwargs):
    config = LaunchConfiguration("config").perform(context)
    stereo = LaunchConfiguration("stereo").perform(context).lower() in TRUE
    if not config:
        config = os.path.join(get_package_share_directory("vio_backend"), "config",
                              CONFIGS[stereo])
    namespace = LaunchConfiguration("namespace").perform(context)
    backend = LaunchConfiguration("backend").perform(context)
    bag = LaunchConfiguration("bag").perform(context)
    rate = float(LaunchConfiguration("rate").perform(context))
    use_sim_time = LaunchConfiguration("use_sim_time").perform(context).lower() in TRUE
    with open(config) as handle:
        parameters = parameters_from_yaml(handle.read())
    cameras = parameters.get("cameras.count", 1)
    if stereo and cameras != 2:
        raise RuntimeError(f"stereo:=true, but {config} sets cameras.count {cameras}: set "
                           "cameras.count: 2 (and camera1.*) in it, or leave config out to "
                           f"use the package's {CONFIGS[True]}")
    if backend:
        parameters["backend"] = backend
    parameters["use_sim_time"] = use_sim_time or bool(bag)
    actions = [Node(package="vio_backend", executable="vio_node", name="vio_backend",
                    namespace=namespace, parameters=[parameters], output="screen",
                    emulate_tty=True)]
    if bag:
        player = Node(package="vio_backend", executable="vio_bag_player",
                      name="vio_bag_player", namespace=namespace,
                      parameters=[{"bag": os.path.abspath(bag), "rate": rate}],
                      output="screen", emulate_tty=True)
        actions.append(player)
        if LaunchConfiguration("exit_on_bag_end").perform(context).lower() in TRUE:
            actions.append(RegisterEventHandler(OnProcessExit(
                target_action=player,
                on_exit=[EmitEvent(event=Shutdown(reason="the bag player exited"))])))
    return actions


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("config", default_value="",
                              description="ROS 2 parameter file with a 'vio_backend:' block; "
                                          f"empty: the package's config/{CONFIGS[False]} "
                                          f"({CONFIGS[True]} with stereo)"),
        DeclareLaunchArgument("stereo", default_value="false",
                              description="Use both cameras of a stereo rig (cameras.count "
                                          f"2): selects config/{CONFIGS[True]} when config "
                                          "is empty, and requires a given config to be "
                                          "stereo"),
        DeclareLaunchArgument("use_sim_time", default_value="false",
                              description="Follow /clock (true whenever a bag is played)"),
        DeclareLaunchArgument("namespace", default_value="",
                              description="Namespace of the node (and of the played topics)"),
        DeclareLaunchArgument("backend", default_value="",
                              description="isam2 or fixed_lag; empty keeps the file's value"),
        DeclareLaunchArgument("bag", default_value="",
                              description="rosbag2 directory to play with vio_bag_player"),
        DeclareLaunchArgument("rate", default_value="1.0",
                              description="Bag playback speed (1.0 = real time)"),
        DeclareLaunchArgument("exit_on_bag_end", default_value="true",
                              description="With bag: shut the launch (and the node) down "
                                          "when the player exits"),
        OpaqueFunction(function=_setup),
    ])
