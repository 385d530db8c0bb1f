"""rclpy's side of message handling, tested without rclpy.

Stand-in message classes are generated from the rosbags typestore's definitions and
enforce what rclpy's generated classes enforce (Python float for float fields, int for
integers, bytes of length 1 for ``byte``, float64 numpy arrays of the right size for
fixed arrays, ``array.array`` of the right type code for numeric sequences, instances of
the right class for nested messages). They are installed as the modules ``RclpyTypes``
imports (``nav_msgs.msg`` ...), so the builders, the bag player's converter and the node's
logic run here exactly as they would with rclpy.
"""
from __future__ import annotations

import array
import itertools
import sys
import types as pytypes
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Nodetype

from vio_backend.core.camera import CameraModel
from vio_backend.core.config import Config
from vio_backend.core.types import FeatureFrame, ImuSample, NavEstimate
from vio_backend.io import messages as m
from vio_backend.io.bag import read_messages
from vio_backend.ros.convert import convert
from vio_backend.ros.logic import NodeLogic
from vio_backend.ros.rclpy_types import RclpyTypes

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "mh01_features"
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

TYPECODES = {"float32": "f", "float64": "d", "int8": "b", "uint8": "B", "int16": "h",
             "uint16": "H", "int32": "i", "uint32": "I", "int64": "q", "uint64": "Q"}
FLOATS = ("float32", "float64")


def _scalar(base: str) -> tuple[Any, Any]:
    """(default, check) of a scalar field, as rosidl_generator_py asserts them."""
    if base == "bool":
        return False, lambda v: isinstance(v, bool)
    if base in ("byte", "octet"):
        return b"\x00", lambda v: isinstance(v, bytes) and len(v) == 1
    if base == "string":
        return "", lambda v: isinstance(v, str)
    if base in FLOATS:
        return 0.0, lambda v: isinstance(v, float)
    return 0, lambda v: isinstance(v, int) and not isinstance(v, bool)


class FakeRclpy:
    """Generated stand-ins for rclpy message classes, one per typestore type."""

    def __init__(self) -> None:
        self.classes: dict[str, type] = {}

    def cls(self, name: str) -> type:
        if name not in self.classes:
            self.classes[name] = self._make(name)
        return self.classes[name]

    def _field(self, kind: Any, detail: Any) -> tuple[Any, Any]:
        """(default factory, check) for one field definition."""
        if kind == Nodetype.BASE:
            default, check = _scalar(detail[0])
            return (lambda: default), check
        if kind == Nodetype.NAME:
            sub = self.cls(detail)
            return sub, lambda v: isinstance(v, sub)
        (sub_kind, sub_detail), size = detail
        if sub_kind == Nodetype.BASE and sub_detail[0] in TYPECODES:
            base = sub_detail[0]
            if kind == Nodetype.ARRAY:
                dtype = np.dtype(TYPECODES[base])
                return (lambda: np.zeros(size, dtype=dtype)), (
                    lambda v: isinstance(v, np.ndarray) and v.dtype == dtype and v.size == size)
            code = TYPECODES[base]
            return (lambda: array.array(code)), (
                lambda v: isinstance(v, array.array) and v.typecode == code)
        element_default, element_check = self._field(sub_kind, sub_detail)
        if kind == Nodetype.ARRAY:
            return (lambda: [element_default() for _ in range(size)]), (
                lambda v: isinstance(v, list) and len(v) == size and all(map(element_check, v)))
        return list, lambda v: isinstance(v, list) and all(map(element_check, v))

    def _make(self, name: str) -> type:
        _, fields = TYPESTORE.fielddefs[name]
        specs = {fname: self._field(kind, detail) for fname, (kind, detail) in fields}

        class Message:
            __slots__ = tuple(specs)

            def __init__(self, **kwargs: Any) -> None:
                unknown = set(kwargs) - set(specs)
                assert not unknown, f"Invalid arguments passed to constructor: {unknown}"
                for fname, (factory, _) in specs.items():
                    object.__setattr__(self, fname, factory())
                for fname, value in kwargs.items():
                    setattr(self, fname, value)

            def __setattr__(self, fname: str, value: Any) -> None:
                assert fname in specs, f"{name} has no field {fname}"
                assert specs[fname][1](value), f"{name}.{fname}: rclpy refuses {value!r}"
                object.__setattr__(self, fname, value)

        Message.__name__ = Message.__qualname__ = name.rsplit("/", 1)[-1]
        return Message


@pytest.fixture
def fake_rclpy(monkeypatch) -> FakeRclpy:
    """Installs stand-in modules for every message package of the typestore."""
    fake = FakeRclpy()
    modules: dict[str, pytypes.ModuleType] = {}
    for name in TYPESTORE.fielddefs:
        package, kind, type_ = name.split("/")
        module = modules.setdefault(f"{package}.{kind}", pytypes.ModuleType(f"{package}.{kind}"))
        setattr(module, type_, fake.cls(name))
    for module_name, module in modules.items():
        monkeypatch.setitem(sys.modules, module_name, module)
    return fake


def test_classes_are_imported_by_type_name(fake_rclpy):
    types = RclpyTypes()
    assert types.cls("nav_msgs/msg/Odometry") is fake_rclpy.cls("nav_msgs/msg/Odometry")
    assert types.cls("nav_msgs/msg/Odometry") is types.cls("nav_msgs/msg/Odometry")
    with pytest.raises(LookupError, match="no_such_msgs/msg/Thing is not installed"):
        types.cls("no_such_msgs/msg/Thing")
    with pytest.raises(ValueError, match="not a ROS 2 type name"):
        types.cls("Odometry")


def test_sequences_and_bytes_are_what_rclpy_wants():
    types = RclpyTypes()
    f32 = types.float32_seq(np.array([1.5, 2.5]))
    f64 = types.float64_seq([1.0, 2.0, 3.0])
    assert (f32.typecode, list(f32)) == ("f", [1.5, 2.5])
    assert (f64.typecode, list(f64)) == ("d", [1.0, 2.0, 3.0])
    assert types.byte(2) == b"\x02"
    assert m.RosbagsTypes(TYPESTORE).byte(2) == 2


def estimate() -> NavEstimate:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    return NavEstimate(t_ns=1_403_636_600_123_456_789, R_WB=np.eye(3),
                       p_WB=np.array([1.0, 2.0, 3.0]), v_W=np.array([0.1, 0.2, 0.3]),
                       bias_acc=np.zeros(3), bias_gyro=np.zeros(3), pose_cov=A @ A.T,
                       vel_cov=np.eye(3) * 0.01, omega_B=np.array([0.0, 0.0, 0.5]))


def test_builders_make_valid_rclpy_messages(fake_rclpy):
    """Every builder, through RclpyTypes, satisfies rclpy's field checks and reads back."""
    types = RclpyTypes()
    est = estimate()
    pose_cov, twist_cov = np.diag(np.arange(1.0, 7.0)), np.eye(6) * 0.5
    odo = m.odometry_from_msg(m.odometry_msg(types, est, pose_cov, twist_cov, "odom", "base"))
    assert odo.t_ns == est.t_ns and np.allclose(odo.pose_cov, pose_cov)
    assert (odo.frame_id, odo.child_frame_id) == ("odom", "base")

    sample = ImuSample(5_000_000_001, np.array([0.1, 0.2, 9.8]), np.array([0.01, 0.0, -0.02]))
    back = m.imu_from_msg(m.imu_to_msg(types, sample))
    assert back.t_ns == sample.t_ns and np.allclose(back.acc, sample.acc)

    frame = FeatureFrame(7_000_000_000, np.array([3, 9]), np.array([[0.1, 0.2], [-0.3, 0.4]]))
    cloud = m.features_to_msg(types, frame, uv=np.array([[10.0, 20.0], [30.0, 40.0]]))
    parsed = m.features_from_msg(cloud)
    assert list(parsed.frame.ids) == [3, 9] and np.allclose(parsed.uv, [[10, 20], [30, 40]])

    camera = CameraModel.from_config(Config())
    assert np.allclose(m.camera_from_info(m.camera_info_msg(types, camera, 0)).K, camera.K)

    (tf,) = m.transforms_from_msg(m.tf_static_msg(types, np.eye(4), 3, "a", "b"))
    assert (tf.parent, tf.child, tf.t_ns) == ("a", "b", 3)

    poses = [m.pose_stamped_msg(types, t, np.zeros(3), np.array([0, 0, 0, 1.0]), "odom")
             for t in (1, 2)]
    assert [p.t_ns for p in m.path_from_msg(m.path_msg(types, 2, "odom", poses))] == [1, 2]

    clock = m.clock_msg(types, 12_000_000_005)
    assert m.stamp_to_ns(clock.clock) == 12_000_000_005

    report = m.DiagnosticReport(2, "vio", "lost: no tracks", "", [("keyframes", "12")])
    diag = m.diagnostic_array_msg(types, 9, [report])
    assert diag.status[0].level == b"\x02"
    assert m.diagnostics_from_msg(diag) == [report]


def test_diagnostics_round_trip_through_cdr():
    types = m.RosbagsTypes(TYPESTORE)
    report = m.DiagnosticReport(1, "vio", "initializing: waiting", "hw", [("a", "1"), ("b", "")])
    msg = m.diagnostic_array_msg(types, 1_000_000_007, [report])
    data = TYPESTORE.serialize_cdr(msg, msg.__msgtype__)
    back = TYPESTORE.deserialize_cdr(data, msg.__msgtype__)
    assert m.diagnostics_from_msg(back) == [report]
    assert m.stamp_to_ns(back.header.stamp) == 1_000_000_007


def first_of_each_topic() -> dict[str, Any]:
    found: dict[str, Any] = {}
    for topic, _, _, msg in read_messages(BUNDLED, ["/imu0", "/cam0/features",
                                                    "/cam0/camera_info", "/tf_static",
                                                    "/groundtruth"]):
        found.setdefault(topic, msg)
        if len(found) == 5:
            break
    return found


def test_every_bag_topic_converts_to_rclpy_classes(fake_rclpy):
    """The player's converter: bag messages become rclpy messages that read the same."""
    types = RclpyTypes()
    msgs = first_of_each_topic()
    assert len(msgs) == 5
    for topic, msg in msgs.items():
        out = convert(msg, types)
        assert type(out) is fake_rclpy.cls(msg.__msgtype__), topic
    imu, cloud = msgs["/imu0"], msgs["/cam0/features"]
    a, b = m.imu_from_msg(imu), m.imu_from_msg(convert(imu, types))
    assert a.t_ns == b.t_ns and np.array_equal(a.acc, b.acc) and np.array_equal(a.gyro, b.gyro)
    assert convert(imu, types).orientation_covariance.dtype == np.float64
    pa, pb = m.features_from_msg(cloud), m.features_from_msg(convert(cloud, types))
    assert np.array_equal(pa.frame.ids, pb.frame.ids) and np.array_equal(pa.uv, pb.uv)
    assert np.allclose(pa.frame.xy, pb.frame.xy, atol=0, rtol=0)
    assert convert(cloud, types).channels[0].values.typecode == "f"
    info = convert(msgs["/cam0/camera_info"], types)
    assert info.d.typecode == "d" and info.k.shape == (9,)
    assert np.allclose(m.camera_from_info(info).K, m.camera_from_info(msgs["/cam0/camera_info"]).K)
    (tf,) = m.transforms_from_msg(convert(msgs["/tf_static"], types))
    (tf0,) = m.transforms_from_msg(msgs["/tf_static"])
    assert tf == tf0[:3] + (tf.T_parent_child,) and np.allclose(tf.T_parent_child, tf0.T_parent_child)
    gt = m.posestamped_to_pose(convert(msgs["/groundtruth"], types))
    gt0 = m.posestamped_to_pose(msgs["/groundtruth"])
    assert gt.t_ns == gt0.t_ns and np.array_equal(gt.position, gt0.position)


def test_byte_fields_and_errors(fake_rclpy):
    types = RclpyTypes()
    status = TYPESTORE.types["diagnostic_msgs/msg/DiagnosticStatus"](
        level=2, name="n", message="", hardware_id="", values=[])
    assert convert(status, types).level == b"\x02"
    with pytest.raises(TypeError, match="carries no ROS type name"):
        convert(object(), types)


def test_the_node_logic_runs_on_rclpy_classes(fake_rclpy):
    """What the node does, with rclpy-style messages in and out."""
    types = RclpyTypes()
    logic = NodeLogic(Config(), types, warn=lambda _: None, wall_clock=lambda: 0.0)
    published = 0
    topics = ["/imu0", "/cam0/features"]
    for topic, _, _, msg in itertools.islice(read_messages(BUNDLED, topics), 1300):
        msg = convert(msg, types)
        pubs = logic.on_imu(msg) if topic == "/imu0" else logic.on_features(msg)
        published += len(pubs.odometry)
        for out in pubs.odometry + [pubs.imu_odometry, pubs.tf, pubs.path]:
            assert out is None or type(out).__name__ in ("Odometry", "TFMessage", "Path")
    assert published > 3
    assert type(logic.diagnostics()).__name__ == "DiagnosticArray"
    assert type(logic.static_transforms()).__name__ == "TFMessage"
    assert type(logic.reset("test").path).__name__ == "Path"
