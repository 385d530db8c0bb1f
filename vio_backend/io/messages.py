"""ROS messages <-> core types, for rosbags messages and rclpy messages alike.

Readers only read attributes (duck typing), so they accept rosbags typestore instances,
rclpy messages and anything else with the ROS 2 field names. Builders construct messages
through a :class:`MessageTypes` adapter, so the same code fills a bag (rosbags) or a
publisher (rclpy). The two libraries differ only in how they want unbounded numeric
sequences: rosbags wants numpy arrays, rclpy ``array.array``; the adapter hides that.

Feature tracks follow DESIGN §3 (sensor_msgs/PointCloud in the VINS-Mono layout).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

import numpy as np

from ..core.camera import CameraModel
from ..core.geometry import quat_to_rot, rot_to_quat
from ..core.types import FeatureFrame, ImuSample, NavEstimate

NS_PER_S = 10**9

VINS_MONO_ORDER = ("id", "u", "v", "velocity_x", "velocity_y")
VINS_FUSION_ORDER = ("id", "camera_id", "u", "v", "velocity_x", "velocity_y")
KNOWN_CHANNELS = frozenset(VINS_FUSION_ORDER)
# Ids at or beyond these are unusable: integers stop being exact in a float64 at 2**53
# (float32 channels can still hold integral values up to 3e38), and camera ids are small.
MAX_TRACK_ID = 2**53
MAX_CAMERA_ID = 2**31


class MessageError(ValueError):
    """A message whose layout cannot be read; the text says why, in one line."""


# --------------------------------------------------------------------------- time


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> integer nanoseconds, exactly."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp_fields(t_ns: int) -> tuple[int, int]:
    """Integer nanoseconds -> (sec, nanosec) with 0 <= nanosec < 1e9 (ROS's convention)."""
    sec, nanosec = divmod(int(t_ns), NS_PER_S)
    return sec, nanosec


# --------------------------------------------------------------------------- adapters


class MessageTypes(ABC):
    """How builders obtain message classes and numeric sequences.

    ``cls('sensor_msgs/msg/Imu')`` returns the class; every builder constructs messages
    with all fields passed as keywords, which both rosbags and rclpy classes accept.
    Fixed-size arrays (covariances, K) are passed as float64 numpy arrays, which both
    accept; unbounded sequences go through ``float32_seq`` / ``float64_seq``.
    """

    @abstractmethod
    def cls(self, name: str) -> Any:
        """The message class of a ROS 2 type name such as 'sensor_msgs/msg/Imu'."""

    @abstractmethod
    def float32_seq(self, values: np.ndarray | Sequence[float]) -> Any:
        """A ``float32[]`` field value."""

    @abstractmethod
    def float64_seq(self, values: np.ndarray | Sequence[float]) -> Any:
        """A ``float64[]`` field value."""

    def byte(self, value: int) -> Any:
        """A ``byte`` (IDL octet) field value: an int for rosbags, ``bytes`` of length 1 for
        rclpy (which overrides this)."""
        return int(value)


class RosbagsTypes(MessageTypes):
    """Message classes of a rosbags typestore (default: ROS 2 Jazzy)."""

    def __init__(self, typestore: Any = None) -> None:
        if typestore is None:
            from rosbags.typesys import Stores, get_typestore

            typestore = get_typestore(Stores.ROS2_JAZZY)
        self.typestore = typestore

    def cls(self, name: str) -> Any:
        return self.typestore.types[name]

    def float32_seq(self, values: np.ndarray | Sequence[float]) -> np.ndarray:
        return np.asarray(values, dtype=np.float32).ravel()

    def float64_seq(self, values: np.ndarray | Sequence[float]) -> np.ndarray:
        return np.asarray(values, dtype=np.float64).ravel()


# --------------------------------------------------------------------------- small parts


def _header(types: MessageTypes, t_ns: int, frame_id: str) -> Any:
    sec, nanosec = ns_to_stamp_fields(t_ns)
    stamp = types.cls("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec)
    return types.cls("std_msgs/msg/Header")(stamp=stamp, frame_id=frame_id)


def _vector3(types: MessageTypes, v: np.ndarray) -> Any:
    x, y, z = (float(c) for c in v)
    return types.cls("geometry_msgs/msg/Vector3")(x=x, y=y, z=z)


def _quaternion(types: MessageTypes, q_xyzw: np.ndarray) -> Any:
    x, y, z, w = (float(c) for c in q_xyzw)
    return types.cls("geometry_msgs/msg/Quaternion")(x=x, y=y, z=z, w=w)


def _pose(types: MessageTypes, p: np.ndarray, q_xyzw: np.ndarray) -> Any:
    x, y, z = (float(c) for c in p)
    position = types.cls("geometry_msgs/msg/Point")(x=x, y=y, z=z)
    return types.cls("geometry_msgs/msg/Pose")(position=position,
                                               orientation=_quaternion(types, q_xyzw))


def _xyz(v: Any) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=float)


def _xyzw(q: Any) -> np.ndarray:
    return np.array([q.x, q.y, q.z, q.w], dtype=float)


def _covariance(values: Any) -> np.ndarray:
    return np.asarray(values, dtype=float).reshape(6, 6)


# --------------------------------------------------------------------------- IMU


def imu_from_msg(msg: Any) -> ImuSample:
    """sensor_msgs/Imu -> ImuSample (acc = linear_acceleration, gyro = angular_velocity)."""
    return ImuSample(t_ns=stamp_to_ns(msg.header.stamp), acc=_xyz(msg.linear_acceleration),
                     gyro=_xyz(msg.angular_velocity))


def imu_to_msg(types: MessageTypes, sample: ImuSample, frame_id: str = "imu0") -> Any:
    """ImuSample -> sensor_msgs/Imu. No orientation is given: orientation_covariance[0] = -1
    says so (sensor_msgs convention); all-zero covariances mean "unknown"."""
    orientation_cov = np.zeros(9)
    orientation_cov[0] = -1.0
    return types.cls("sensor_msgs/msg/Imu")(
        header=_header(types, sample.t_ns, frame_id),
        orientation=_quaternion(types, (0.0, 0.0, 0.0, 1.0)),
        orientation_covariance=orientation_cov,
        angular_velocity=_vector3(types, sample.gyro),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=_vector3(types, sample.acc),
        linear_acceleration_covariance=np.zeros(9),
    )


# --------------------------------------------------------------------------- features


@dataclass(frozen=True)
class ParsedFeatures:
    """A feature message read back: the frame the estimator uses, the optional extras
    (``uv`` measured distorted pixels, ``velocity`` normalized-coordinate velocity, None
    when the message has no such channels) and how many features were dropped because
    they were unusable (non-finite values, negative, fractional or huge ids, duplicates)."""

    frame: FeatureFrame
    uv: np.ndarray | None
    velocity: np.ndarray | None
    dropped: int


def _channel_columns(msg: Any, n_points: int) -> tuple[list[str], list[np.ndarray]]:
    names, columns = [], []
    for index, channel in enumerate(msg.channels):
        name = str(channel.name).strip()
        values = np.asarray(channel.values, dtype=float).ravel()
        if len(values) != n_points:
            label = f"'{name}'" if name else f"#{index}"
            raise MessageError(f"channel {label} has {len(values)} values for {n_points} points")
        names.append(name)
        columns.append(values)
    return names, columns


def _named_layout(names: list[str], columns: list[np.ndarray]) -> dict[str, np.ndarray]:
    found: dict[str, np.ndarray] = {}
    for name, values in zip(names, columns):
        if name not in KNOWN_CHANNELS:
            continue  # unnamed or foreign channels (intensity, ...) are not ours to read
        if name in found:
            raise MessageError(f"channel '{name}' appears twice")
        found[name] = values
    if "id" not in found:
        listed = ", ".join(repr(n) for n in names)
        raise MessageError(f"no 'id' channel (channels: {listed})")
    for a, b in (("u", "v"), ("velocity_x", "velocity_y")):
        if (a in found) != (b in found):
            have, missing = (a, b) if a in found else (b, a)
            raise MessageError(f"channel '{have}' without '{missing}'")
    return found


def _unnamed_layout(columns: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Columns by position; a 5-channel layout's 'id' is still encoded with the camera."""
    if len(columns) == 5:
        return dict(zip(VINS_MONO_ORDER, columns))
    if len(columns) == 6:
        return dict(zip(VINS_FUSION_ORDER, columns))
    if not columns:
        raise MessageError("no channels: the message carries no track ids")
    raise MessageError(f"{len(columns)} unnamed channels; expected 5 (VINS-Mono: "
                       f"{' '.join(VINS_MONO_ORDER)}) or 6 (VINS-Fusion: "
                       f"{' '.join(VINS_FUSION_ORDER)})")


def features_from_msg(msg: Any, n_cams: int = 1) -> ParsedFeatures:
    """sensor_msgs/PointCloud feature tracks (DESIGN §3) -> ParsedFeatures.

    ``points[i] = (x, y, 1)`` are normalized coordinates (z is not read). Named channels are
    found by name in any order (``id`` required; ``u``/``v``, ``velocity_x``/``velocity_y``
    and ``camera_id`` optional; unknown names ignored). Unnamed channels are read by count:
    5 in the VINS-Mono order, whose id encodes ``feature_id * n_cams + camera``, or 6 in
    the VINS-Fusion order (``n_cams`` applies only to the 5-channel layout). Raises
    :class:`MessageError` for a layout that cannot be read; unusable individual features
    are dropped and counted instead.
    """
    if n_cams < 1:
        raise ValueError(f"n_cams must be >= 1, got {n_cams}")
    n = len(msg.points)
    xy = np.array([(p.x, p.y) for p in msg.points], dtype=float).reshape(n, 2)
    names, columns = _channel_columns(msg, n)
    t_ns = stamp_to_ns(msg.header.stamp)
    if n == 0:
        empty = FeatureFrame(t_ns, np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
        return ParsedFeatures(empty, None, None, 0)
    named = any(names)
    layout = _named_layout(names, columns) if named else _unnamed_layout(columns)

    ids = layout["id"]  # checked for integrality before any decoding
    cams = layout.get("camera_id", np.zeros(n))
    uv = np.column_stack([layout["u"], layout["v"]]) if "u" in layout else None
    velocity = (np.column_stack([layout["velocity_x"], layout["velocity_y"]])
                if "velocity_x" in layout else None)

    finite = np.all(np.isfinite(xy), axis=1) & np.isfinite(ids) & np.isfinite(cams)
    for extra in (uv, velocity):
        if extra is not None:
            finite &= np.all(np.isfinite(extra), axis=1)
    with np.errstate(invalid="ignore"):
        integral = ((ids >= 0) & (ids < MAX_TRACK_ID) & (ids == np.floor(ids))
                    & (cams >= 0) & (cams < MAX_CAMERA_ID) & (cams == np.floor(cams)))
    usable = finite & integral
    keep = np.flatnonzero(usable)
    if not named and len(columns) == 5:
        with np.errstate(invalid="ignore"):
            ids, cams = np.floor_divide(ids, n_cams), np.mod(ids, n_cams)
    # A (track, camera) pair seen twice in one image is a tracker fault: keep the first.
    pairs = np.column_stack([ids[keep], cams[keep]])
    _, first = np.unique(pairs, axis=0, return_index=True)
    keep = keep[np.sort(first)]

    frame = FeatureFrame(t_ns, ids[keep].astype(np.int64), xy[keep],
                         cams[keep].astype(np.int64))
    return ParsedFeatures(frame, None if uv is None else uv[keep],
                          None if velocity is None else velocity[keep], n - len(keep))


def features_to_msg(types: MessageTypes, frame: FeatureFrame, frame_id: str = "cam0",
                    uv: np.ndarray | None = None,
                    velocities: np.ndarray | None = None) -> Any:
    """FeatureFrame -> sensor_msgs/PointCloud with named channels in the VINS-Mono order
    (id, u, v, velocity_x, velocity_y) plus camera_id.

    Without ``uv`` the u/v channels are left out (there is no neutral pixel value);
    without ``velocities`` they are 0, VINS-Mono's value for a first observation.
    Ids are stored as float32, exact up to 2**24.
    """
    n = len(frame)
    if n and int(np.max(frame.ids)) >= 2**24:
        raise ValueError(f"track id {int(np.max(frame.ids))} does not fit a float32 exactly")
    point = types.cls("geometry_msgs/msg/Point32")
    channel = types.cls("sensor_msgs/msg/ChannelFloat32")
    points = [point(x=float(x), y=float(y), z=1.0) for x, y in np.asarray(frame.xy).reshape(n, 2)]
    vel = np.zeros((n, 2)) if velocities is None else np.asarray(velocities).reshape(n, 2)
    columns: list[tuple[str, np.ndarray]] = [("id", np.asarray(frame.ids))]
    if uv is not None:
        uv = np.asarray(uv).reshape(n, 2)
        columns += [("u", uv[:, 0]), ("v", uv[:, 1])]
    columns += [("velocity_x", vel[:, 0]), ("velocity_y", vel[:, 1]),
                ("camera_id", np.asarray(frame.camera_ids))]
    return types.cls("sensor_msgs/msg/PointCloud")(
        header=_header(types, frame.t_ns, frame_id),
        points=points,
        channels=[channel(name=name, values=types.float32_seq(values))
                  for name, values in columns],
    )


# --------------------------------------------------------------------------- poses and tf


class StampedPose(NamedTuple):
    t_ns: int
    frame_id: str
    position: np.ndarray
    quat_xyzw: np.ndarray


def posestamped_to_pose(msg: Any) -> StampedPose:
    """geometry_msgs/PoseStamped -> (t_ns, frame_id, position, quaternion xyzw)."""
    return StampedPose(stamp_to_ns(msg.header.stamp), str(msg.header.frame_id),
                       _xyz(msg.pose.position), _xyzw(msg.pose.orientation))


def pose_stamped_msg(types: MessageTypes, t_ns: int, position: np.ndarray,
                     quat_xyzw: np.ndarray, frame_id: str = "world") -> Any:
    """A geometry_msgs/PoseStamped."""
    return types.cls("geometry_msgs/msg/PoseStamped")(header=_header(types, t_ns, frame_id),
                                                      pose=_pose(types, position, quat_xyzw))


class StampedTransform(NamedTuple):
    t_ns: int
    parent: str
    child: str
    T_parent_child: np.ndarray  # 4x4, maps child-frame points into the parent frame


def transforms_from_msg(msg: Any) -> list[StampedTransform]:
    """tf2_msgs/TFMessage -> one StampedTransform per entry."""
    out = []
    for tf in msg.transforms:
        T = np.eye(4)
        T[:3, :3] = quat_to_rot(_xyzw(tf.transform.rotation))
        T[:3, 3] = _xyz(tf.transform.translation)
        out.append(StampedTransform(stamp_to_ns(tf.header.stamp), str(tf.header.frame_id),
                                    str(tf.child_frame_id), T))
    return out


def tf_static_msg(types: MessageTypes, T_parent_child: np.ndarray, t_ns: int,
                  parent: str = "imu0", child: str = "cam0") -> Any:
    """tf2_msgs/TFMessage holding one transform; with the defaults, the camera extrinsic
    T_BC (imu0 -> cam0: maps cam0 points into imu0)."""
    T = np.asarray(T_parent_child, dtype=float)
    transform = types.cls("geometry_msgs/msg/Transform")(
        translation=_vector3(types, T[:3, 3]), rotation=_quaternion(types, rot_to_quat(T[:3, :3])))
    stamped = types.cls("geometry_msgs/msg/TransformStamped")(
        header=_header(types, t_ns, parent), child_frame_id=child, transform=transform)
    return types.cls("tf2_msgs/msg/TFMessage")(transforms=[stamped])


def path_msg(types: MessageTypes, t_ns: int, frame_id: str, poses: Sequence[Any]) -> Any:
    """nav_msgs/Path of already built geometry_msgs/PoseStamped messages."""
    return types.cls("nav_msgs/msg/Path")(header=_header(types, t_ns, frame_id), poses=list(poses))


def path_from_msg(msg: Any) -> list[StampedPose]:
    """nav_msgs/Path -> its poses, in order."""
    return [posestamped_to_pose(pose) for pose in msg.poses]


# --------------------------------------------------------------------------- clock


def clock_msg(types: MessageTypes, t_ns: int) -> Any:
    """rosgraph_msgs/Clock at ``t_ns`` (what a player publishes on /clock)."""
    sec, nanosec = ns_to_stamp_fields(t_ns)
    return types.cls("rosgraph_msgs/msg/Clock")(
        clock=types.cls("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec))


# --------------------------------------------------------------------------- diagnostics

DIAGNOSTIC_OK, DIAGNOSTIC_WARN, DIAGNOSTIC_ERROR, DIAGNOSTIC_STALE = 0, 1, 2, 3


class DiagnosticReport(NamedTuple):
    """One diagnostic_msgs/DiagnosticStatus as plain data; ``level`` is 0 OK, 1 WARN,
    2 ERROR, 3 STALE; ``values`` are (key, value) pairs of strings."""

    level: int
    name: str
    message: str
    hardware_id: str
    values: list[tuple[str, str]]


def diagnostic_array_msg(types: MessageTypes, t_ns: int,
                         reports: Sequence[DiagnosticReport]) -> Any:
    """diagnostic_msgs/DiagnosticArray of the reports, stamped ``t_ns``."""
    key_value = types.cls("diagnostic_msgs/msg/KeyValue")
    status = types.cls("diagnostic_msgs/msg/DiagnosticStatus")
    return types.cls("diagnostic_msgs/msg/DiagnosticArray")(
        header=_header(types, t_ns, ""),
        status=[status(level=types.byte(r.level), name=r.name, message=r.message,
                       hardware_id=r.hardware_id,
                       values=[key_value(key=str(k), value=str(v)) for k, v in r.values])
                for r in reports])


def diagnostics_from_msg(msg: Any) -> list[DiagnosticReport]:
    """diagnostic_msgs/DiagnosticArray -> reports (level as an int for both libraries)."""
    out = []
    for s in msg.status:
        level = s.level
        level = level[0] if isinstance(level, (bytes, bytearray)) else int(level)
        out.append(DiagnosticReport(level, str(s.name), str(s.message), str(s.hardware_id),
                                    [(str(kv.key), str(kv.value)) for kv in s.values]))
    return out


# --------------------------------------------------------------------------- camera info


def camera_info_msg(types: MessageTypes, camera: CameraModel, t_ns: int,
                    frame_id: str = "cam0") -> Any:
    """sensor_msgs/CameraInfo of a camera model: 'plumb_bob' (k1 k2 p1 p2 0) for radtan and
    no distortion, 'equidistant' (k1..k4) for equidistant. Unrectified: R = I, P = [K | 0]."""
    if camera.distortion_model == "equidistant":
        model, d = "equidistant", camera.coefficients
    else:
        model, d = "plumb_bob", np.append(camera.coefficients, 0.0)
    P = np.hstack([camera.K, np.zeros((3, 1))])
    roi = types.cls("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0,
                                                         width=0, do_rectify=False)
    return types.cls("sensor_msgs/msg/CameraInfo")(
        header=_header(types, t_ns, frame_id), height=camera.height, width=camera.width,
        distortion_model=model, d=types.float64_seq(d), k=camera.K.ravel().copy(),
        r=np.eye(3).ravel(), p=P.ravel(), binning_x=0, binning_y=0, roi=roi)


def camera_from_info(msg: Any) -> CameraModel:
    """sensor_msgs/CameraInfo -> CameraModel (plumb_bob / rational_polynomial without the
    higher terms -> radtan; equidistant -> equidistant)."""
    d = np.asarray(msg.d, dtype=float).ravel()
    model = str(msg.distortion_model)
    if model in ("plumb_bob", "rational_polynomial"):
        if len(d) < 4 or np.any(d[4:] != 0.0):
            raise MessageError(f"CameraInfo '{model}' with coefficients {d.tolist()}: only "
                               "k1 k2 p1 p2 (the rest zero) are supported")
        kind = "radtan"
    elif model == "equidistant":
        if len(d) != 4:
            raise MessageError(f"CameraInfo 'equidistant' needs 4 coefficients, got {len(d)}")
        kind = "equidistant"
    else:
        raise MessageError(f"CameraInfo distortion model '{model}' is not supported "
                           "(plumb_bob, rational_polynomial, equidistant)")
    K = np.asarray(msg.k, dtype=float).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise MessageError("CameraInfo has no intrinsics (K is zero)")
    return CameraModel(K, kind, d[:4], (int(msg.width), int(msg.height)))


# --------------------------------------------------------------------------- odometry


class OdometryReading(NamedTuple):
    t_ns: int
    frame_id: str
    child_frame_id: str
    position: np.ndarray
    quat_xyzw: np.ndarray
    linear: np.ndarray     # body velocity in child_frame_id
    angular: np.ndarray    # body rate in child_frame_id
    pose_cov: np.ndarray   # 6x6, ROS order (x y z roll pitch yaw), frame_id axes
    twist_cov: np.ndarray  # 6x6, ROS order, child_frame_id axes


def odometry_msg(types: MessageTypes, est: NavEstimate, pose_cov_ros: np.ndarray,
                 twist_cov_ros: np.ndarray, frame_id: str = "odom",
                 child_frame_id: str = "base_link") -> Any:
    """nav_msgs/Odometry of an estimate. The covariances must already be 6x6 in ROS order
    and frames (``vio_backend.core.covariance`` converts); they are flattened row-major.
    Twist: linear = est.v_B, angular = est.omega_B (both in the body = child frame)."""
    pose_cov = np.asarray(pose_cov_ros, dtype=float)
    twist_cov = np.asarray(twist_cov_ros, dtype=float)
    if pose_cov.shape != (6, 6) or twist_cov.shape != (6, 6):
        raise ValueError(f"covariances must be 6x6, got {pose_cov.shape} and {twist_cov.shape}")
    pose = types.cls("geometry_msgs/msg/PoseWithCovariance")(
        pose=_pose(types, est.p_WB, rot_to_quat(est.R_WB)), covariance=pose_cov.ravel().copy())
    twist = types.cls("geometry_msgs/msg/Twist")(linear=_vector3(types, est.v_B),
                                                 angular=_vector3(types, est.omega_B))
    twist_wc = types.cls("geometry_msgs/msg/TwistWithCovariance")(
        twist=twist, covariance=twist_cov.ravel().copy())
    return types.cls("nav_msgs/msg/Odometry")(header=_header(types, est.t_ns, frame_id),
                                              child_frame_id=child_frame_id, pose=pose,
                                              twist=twist_wc)


def odometry_from_msg(msg: Any) -> OdometryReading:
    """nav_msgs/Odometry -> OdometryReading (covariances reshaped to 6x6)."""
    return OdometryReading(
        stamp_to_ns(msg.header.stamp), str(msg.header.frame_id), str(msg.child_frame_id),
        _xyz(msg.pose.pose.position), _xyzw(msg.pose.pose.orientation),
        _xyz(msg.twist.twist.linear), _xyz(msg.twist.twist.angular),
        _covariance(msg.pose.covariance), _covariance(msg.twist.covariance))
