"""Copy a message into another library's class of the same ROS type, field by field.

The bag player reads messages with rosbags (dataclasses whose ``__msgtype__`` names the
ROS type) and publishes them with rclpy, which wants instances of its own generated
classes. :func:`convert` copies recursively by field name, so any message type works
without a per-type converter. What each destination field accepts is read from the value
a freshly constructed destination message holds there, which is how rclpy's generated
classes describe themselves:

- a numpy array (fixed-size numeric array): the values, cast to its dtype;
- an ``array.array`` (numeric sequence): an array of its type code;
- ``bytes`` (a ``byte`` field, IDL octet): one byte, from the int rosbags holds;
- a list: converted elements (messages, strings, booleans);
- a message: converted recursively; a scalar: cast to its Python type.

Nothing here imports rclpy; the classes come from a :class:`MessageTypes` adapter.
"""
from __future__ import annotations

import array
import dataclasses
from typing import Any

import numpy as np

from ..io.messages import MessageTypes


def type_name(msg: Any) -> str:
    """The ROS type name of a rosbags message ('sensor_msgs/msg/Imu')."""
    name = getattr(msg, "__msgtype__", None)
    if not isinstance(name, str):
        raise TypeError(f"{type(msg).__name__} carries no ROS type name (__msgtype__)")
    return name


def field_names(msg: Any) -> list[str]:
    """The fields of a rosbags message, in definition order. rosbags also keeps the
    type's constants and ``__msgtype__`` as dataclass fields, with defaults; message fields
    are the ones without a default."""
    return [f.name for f in dataclasses.fields(msg)
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]


def _is_message(value: Any) -> bool:
    return dataclasses.is_dataclass(value) and not isinstance(value, type)


def _value(src: Any, current: Any, types: MessageTypes, where: str) -> Any:
    if _is_message(src):
        return convert(src, types)
    if isinstance(current, np.ndarray):
        values = np.asarray(src, dtype=current.dtype)
        if values.shape != current.shape:
            raise ValueError(f"{where}: expected {current.size} values, got {values.size}")
        return values
    if isinstance(current, array.array):
        values = np.ascontiguousarray(src, dtype=np.dtype(current.typecode))
        return array.array(current.typecode, values.tobytes())
    if isinstance(current, bytes):
        if isinstance(src, (bytes, bytearray)):
            return bytes(src)
        if isinstance(src, np.ndarray):  # a sequence of bytes (uint8[] in rosbags)
            return src.astype(np.uint8).tobytes()
        return bytes([int(src)])
    if isinstance(current, list):
        return [_element(v, types, where) for v in src]
    if isinstance(current, bool):
        return bool(src)
    if isinstance(current, int):
        return int(src)
    if isinstance(current, float):
        return float(src)
    if isinstance(current, str):
        return str(src)
    return src


def _element(value: Any, types: MessageTypes, where: str) -> Any:
    if _is_message(value):
        return convert(value, types)
    if isinstance(value, np.generic):
        return value.item()
    return value


def convert(src: Any, types: MessageTypes) -> Any:
    """A message of ``types``' library holding the same values as the rosbags message
    ``src`` (recursively). Raises TypeError/ValueError naming the field that does not fit."""
    name = type_name(src)
    dst = types.cls(name)()
    for field in field_names(src):
        if not hasattr(dst, field):
            raise TypeError(f"{name} has no field '{field}' in the destination class")
        try:
            setattr(dst, field, _value(getattr(src, field), getattr(dst, field), types,
                                       f"{name}.{field}"))
        except (AssertionError, TypeError) as exc:
            raise TypeError(f"{name}.{field}: {exc}") from exc
    return dst
