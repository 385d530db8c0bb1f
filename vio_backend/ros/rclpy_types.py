"""The rclpy side of :class:`~vio_backend.io.messages.MessageTypes`.

Message classes are imported by type name when first asked for
('nav_msgs/msg/Odometry' -> ``nav_msgs.msg.Odometry``); importing this module imports no
ROS package, so it loads (and is tested with stand-in modules) where ROS is absent.
rclpy's generated classes want ``array.array`` for unbounded numeric sequences and
``bytes`` of length 1 for ``byte`` fields; fixed-size arrays take float64 numpy arrays as
the builders pass them.
"""
from __future__ import annotations

import array
import importlib
from typing import Any, Sequence

import numpy as np

from ..io.messages import MessageTypes


class RclpyTypes(MessageTypes):
    """Message classes of the ROS 2 Python packages on ``sys.path``."""

    def __init__(self) -> None:
        self._classes: dict[str, Any] = {}

    def cls(self, name: str) -> Any:
        found = self._classes.get(name)
        if found is None:
            parts = name.split("/")
            if len(parts) != 3 or parts[1] not in ("msg", "srv"):
                raise ValueError(f"not a ROS 2 type name: {name!r} (expected pkg/msg/Type)")
            package, kind, type_ = parts
            try:
                module = importlib.import_module(f"{package}.{kind}")
                found = getattr(module, type_)
            except (ImportError, AttributeError) as exc:
                raise LookupError(f"message type {name} is not installed "
                                  f"({type(exc).__name__}: {exc})") from None
            self._classes[name] = found
        return found

    def float32_seq(self, values: np.ndarray | Sequence[float]) -> array.array:
        return array.array("f", np.ascontiguousarray(values, dtype=np.float32).ravel().tobytes())

    def float64_seq(self, values: np.ndarray | Sequence[float]) -> array.array:
        return array.array("d", np.ascontiguousarray(values, dtype=np.float64).ravel().tobytes())

    def byte(self, value: int) -> bytes:
        return bytes([int(value)])
