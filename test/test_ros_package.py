"""The ROS 2 packaging, checked without ROS: executables, launch file, package.xml, and
the rule that only vio_backend/ros imports rclpy."""
from __future__ import annotations

import ast
import importlib.util
import sys
import types
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "vio_backend"
ROS_IMPORTS = ("rclpy", "launch", "launch_ros", "launch_testing", "rcl_interfaces",
               "sensor_msgs", "nav_msgs", "std_srvs", "tf2_msgs", "diagnostic_msgs")


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_only_the_ros_shell_imports_ros_packages():
    rclpy_modules = {"node.py", "bag_player.py"}
    for path in PACKAGE.rglob("*.py"):
        ros = imported_modules(path) & set(ROS_IMPORTS)
        inside_shell = path.parent.name == "ros" and path.name in rclpy_modules
        assert inside_shell or not ros, f"{path.relative_to(REPO)} imports {sorted(ros)}"
    for name in rclpy_modules:
        assert "rclpy" in imported_modules(PACKAGE / "ros" / name)


def test_console_scripts_point_at_functions_that_exist():
    tree = ast.parse((REPO / "setup.py").read_text())
    scripts = [elt.value for node in ast.walk(tree) if isinstance(node, ast.Dict)
               for key, value in zip(node.keys, node.values)
               if isinstance(key, ast.Constant) and key.value == "console_scripts"
               for elt in value.elts]
    entries = dict(s.replace(" ", "").split("=") for s in scripts)
    assert {"vio-backend", "vio_node", "vio_bag_player"} <= set(entries)
    for target in entries.values():
        module, function = target.split(":")
        spec = importlib.util.find_spec(module)
        assert spec is not None, module
        tree = ast.parse(Path(spec.origin).read_text())
        assert function in {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    setup_cfg = (REPO / "setup.cfg").read_text()
    assert "install_scripts=$base/lib/vio_backend" in setup_cfg  # where ros2 run looks


def test_launch_file_arguments():
    path = REPO / "launch" / "vio_backend.launch.py"
    tree = ast.parse(path.read_text())
    declared = {node.args[0].value for node in ast.walk(tree)
                if isinstance(node, ast.Call) and getattr(node.func, "id", "") ==
                "DeclareLaunchArgument"}
    assert {"config", "stereo", "use_sim_time", "namespace", "backend", "bag", "rate",
            "exit_on_bag_end"} <= declared
    assert "get_package_share_directory" in path.read_text()
    assert "generate_launch_description" in {n.name for n in tree.body
                                             if isinstance(n, ast.FunctionDef)}


def test_package_xml_declares_what_colcon_test_needs():
    root = ET.parse(REPO / "package.xml").getroot()
    assert root.get("format") == "3"
    tags = {(child.tag, child.text) for child in root}
    for dep in ("python3-pytest", "launch_testing", "launch_testing_ros"):
        assert ("test_depend", dep) in tags
    for dep in ("rclpy", "ament_index_python", "launch", "launch_ros", "std_srvs",
                "diagnostic_msgs", "nav_msgs", "sensor_msgs", "tf2_msgs", "rosgraph_msgs",
                "rcl_interfaces", "builtin_interfaces"):
        assert ("exec_depend", dep) in tags, dep
    assert root.find("export/build_type").text == "ament_python"
    email = root.find("maintainer").get("email")
    assert "." in email.split("@")[1]  # colcon misreads the package otherwise


def test_launch_files_and_configs_are_installed():
    setup = (REPO / "setup.py").read_text()
    assert 'glob("launch/*.launch.py")' in setup and 'glob("config/*.yaml")' in setup
    assert (REPO / "resource" / "vio_backend").exists()


class Recorded:
    """A stand-in for a launch action or event: its class name and arguments."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args, self.kwargs = args, kwargs


def stand_in_launch_modules(arguments: dict[str, str]) -> dict[str, types.ModuleType]:
    """The modules the launch file imports, with recording classes; a LaunchConfiguration
    performs to ``arguments[name]``."""
    def module(name: str, **attrs: Any) -> types.ModuleType:
        mod = types.ModuleType(name)
        mod.__dict__.update(attrs)
        return mod

    def recorder(name: str) -> type:
        return type(name, (Recorded,), {})

    class LaunchConfiguration:
        def __init__(self, name: str) -> None:
            self.name = name

        def perform(self, context: Any) -> str:
            return arguments[self.name]

    names = ("DeclareLaunchArgument", "EmitEvent", "OpaqueFunction", "RegisterEventHandler")
    return {
        "ament_index_python": module("ament_index_python"),
        "ament_index_python.packages": module(
            # the source tree stands in for the installed share directory
            "ament_index_python.packages", get_package_share_directory=lambda _: str(REPO)),
        "launch": module("launch", LaunchDescription=recorder("LaunchDescription")),
        "launch.actions": module("launch.actions", **{n: recorder(n) for n in names}),
        "launch.event_handlers": module("launch.event_handlers",
                                        OnProcessExit=recorder("OnProcessExit")),
        "launch.events": module("launch.events", Shutdown=recorder("Shutdown")),
        "launch.substitutions": module("launch.substitutions",
                                       LaunchConfiguration=LaunchConfiguration),
        "launch_ros": module("launch_ros"),
        "launch_ros.actions": module("launch_ros.actions", Node=recorder("Node")),
    }


def launch_actions(monkeypatch: pytest.MonkeyPatch, **given: str) -> list[Any]:
    """What the launch file's setup returns for the given arguments (others default)."""
    arguments = {"config": "", "stereo": "false", "namespace": "",
                 "backend": "", "bag": "", "rate": "1.0", "use_sim_time": "false",
                 "exit_on_bag_end": "true", **given}
    for name, mod in stand_in_launch_modules(arguments).items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location(
        "vio_backend_launch", REPO / "launch" / "vio_backend.launch.py")
    launch_file = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launch_file)
    return launch_file._setup(context=None)


def test_with_a_bag_the_launch_ends_when_the_player_exits(monkeypatch):
    actions = launch_actions(monkeypatch, bag="some_bag")
    node, player, handler = actions
    assert player.kwargs["executable"] == "vio_bag_player"
    assert node.kwargs["parameters"][0]["use_sim_time"] is True
    (on_exit,) = handler.args
    assert type(on_exit).__name__ == "OnProcessExit"
    assert on_exit.kwargs["target_action"] is player
    (emit,) = on_exit.kwargs["on_exit"]
    assert type(emit.kwargs["event"]).__name__ == "Shutdown"


@pytest.mark.parametrize("given", [{"bag": "some_bag", "exit_on_bag_end": "false"}, {}])
def test_without_a_bag_or_when_asked_the_launch_goes_on(monkeypatch, given):
    actions = launch_actions(monkeypatch, **given)
    assert [type(a).__name__ for a in actions] == ["Node"] * (2 if given else 1)


def node_parameters(actions: list[Any]) -> dict[str, Any]:
    (node,) = [a for a in actions if a.kwargs.get("executable") == "vio_node"]
    return node.kwargs["parameters"][0]


@pytest.mark.parametrize("given, cameras", [
    ({}, 1),
    ({"stereo": "true"}, 2),
    ({"stereo": "True", "config": str(REPO / "config" / "euroc_stereo.yaml")}, 2),
    ({"config": str(REPO / "config" / "euroc_stereo.yaml")}, 2),  # the file decides
    ({"stereo": "false", "config": str(REPO / "config" / "euroc.yaml")}, 1),
])
def test_the_stereo_argument_selects_the_stereo_configuration(monkeypatch, given, cameras):
    parameters = node_parameters(launch_actions(monkeypatch, **given))
    assert parameters["cameras.count"] == cameras
    if cameras == 2:
        assert len(parameters["camera1.T_BC"]) == 16


def test_stereo_with_a_monocular_configuration_is_refused(monkeypatch):
    mono = str(REPO / "config" / "euroc.yaml")
    with pytest.raises(RuntimeError, match="cameras.count 1"):
        launch_actions(monkeypatch, stereo="true", config=mono)



def test_the_command_line_reports_the_package_xml_version(capsys):
    """The pip-installed distribution and the ROS package carry one version."""
    from vio_backend import cli

    with pytest.raises(SystemExit) as stop:
        cli.main(["--version"])
    assert stop.value.code == 0
    version = ET.parse(REPO / "package.xml").getroot().findtext("version")
    assert capsys.readouterr().out.strip() == f"vio-backend {version}"
