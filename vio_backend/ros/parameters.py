"""The node's parameters as plain data, derived from the one table in ``core.config``.

Nothing here imports rclpy: the node turns each :class:`Declaration` into an
``rcl_interfaces/ParameterDescriptor`` field by field, and everything that decides what
those fields say (type, range, read-only flag, constraints text), how declared values
become a validated :class:`~vio_backend.core.config.Config`, and how deep the input queues
are, is tested here without ROS.
"""
from __future__ import annotations

import array
import math
import sys
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np

from ..core.config import PARAMETERS, Config, ConfigError, ParamSpec

# rcl_interfaces ranges need both ends; an open end is the largest finite value, which
# every check treats like infinity and every serializer accepts.
FLOAT_MAX = sys.float_info.max
INT64_MAX = 2**63 - 1
INT64_MIN = -(2**63)

# Parameters rclpy declares on every node, or that belong to the middleware: never ours.
ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")
ROS_OWN_PREFIXES = ("qos_overrides.",)

# The input queue never gets shallower than this, whatever the rates say.
MIN_QUEUE_DEPTH = 10


@dataclass(frozen=True)
class Declaration:
    """What ``declare_parameter`` needs for one parameter.

    ``type`` is one of bool, integer, double, string, double_array (the rcl_interfaces
    ParameterType names, lower case); at most one of ``float_range`` / ``integer_range``
    is set, as (from, to), and only for scalar numbers; ``additional_constraints`` is the
    human-readable text for choices and array lengths ('' when there is none).
    """

    name: str
    default: Any
    type: str
    description: str
    read_only: bool
    float_range: tuple[float, float] | None
    integer_range: tuple[int, int] | None
    additional_constraints: str


def _type_of(default: Any) -> str:
    if isinstance(default, bool):
        return "bool"
    if isinstance(default, int):
        return "integer"
    if isinstance(default, float):
        return "double"
    if isinstance(default, str):
        return "string"
    if isinstance(default, list) and all(isinstance(v, float) for v in default):
        return "double_array"
    raise TypeError(f"no ROS parameter type for default {default!r}")


def declaration(spec: ParamSpec) -> Declaration:
    """The declaration of one parameter of the table."""
    kind = _type_of(spec.default)
    float_range = integer_range = None
    has_range = spec.min is not None or spec.max is not None
    if has_range and kind == "double":
        float_range = (float(spec.min) if spec.min is not None else -FLOAT_MAX,
                       float(spec.max) if spec.max is not None else FLOAT_MAX)
    elif has_range and kind == "integer":
        integer_range = (int(spec.min) if spec.min is not None else INT64_MIN,
                         int(spec.max) if spec.max is not None else INT64_MAX)
    constraints = []
    if spec.choices:
        constraints.append("One of: " + ", ".join(spec.choices) + ".")
    if spec.length is not None:
        constraints.append(f"Exactly {spec.length} numbers.")
    default = list(spec.default) if isinstance(spec.default, list) else spec.default
    return Declaration(spec.name, default, kind, spec.description, spec.read_only,
                       float_range, integer_range, " ".join(constraints))


def declarations() -> list[Declaration]:
    """One declaration per parameter of ``core.config.PARAMETERS``, in table order."""
    return [declaration(spec) for spec in PARAMETERS]


def python_value(value: Any) -> Any:
    """A value as rclpy hands it back (``array.array`` for arrays) -> plain Python."""
    if isinstance(value, (array.array, np.ndarray, tuple)):
        return [v.item() if isinstance(v, np.generic) else v for v in value]
    return value


def config_from_parameters(values: Mapping[str, Any]) -> Config:
    """Declared parameter values -> a validated Config; raises ConfigError naming the
    parameter and the reason (for a negative sigma, a non-rigid T_BC, an unknown backend,
    missing intrinsics, ...)."""
    return Config({name: python_value(value) for name, value in values.items()})


def is_ros_own(name: str) -> bool:
    """Whether a parameter belongs to rclpy or the middleware rather than to us."""
    return name in ROS_OWN_PARAMETERS or name.startswith(ROS_OWN_PREFIXES)


def unknown_parameters(override_names: Iterable[str]) -> list[str]:
    """Overrides (from parameter files or the command line) that name no parameter of
    ours: a typo would otherwise be ignored silently by rclpy."""
    ours = {spec.name for spec in PARAMETERS}
    return sorted(n for n in override_names if n not in ours and not is_ros_own(n))


def runtime_changes(cfg: Config, changes: Mapping[str, Any]) -> Config:
    """Validate parameter changes at run time; returns the new Config or raises
    ConfigError. Names that are not ours (rclpy's own) are ignored; read-only ones are
    refused (rclpy refuses them too, this keeps the rule in one place for tests)."""
    ours = {spec.name: spec for spec in PARAMETERS}
    relevant = {}
    for name, value in changes.items():
        spec = ours.get(name)
        if spec is None:
            continue
        if spec.read_only:
            raise ConfigError(name, "is read-only: it can only be set at start-up")
        relevant[name] = python_value(value)
    return cfg.with_values(relevant) if relevant else cfg


def input_queue_depth(rate_hz: float, max_solve_s: float, margin: float) -> int:
    """History depth of an input subscription that holds every message arriving during
    the longest solve: ceil(rate * max_solve_s * margin), at least ``MIN_QUEUE_DEPTH``.

    While GTSAM solves, the GIL is held and no callback takes messages from the
    middleware; a KEEP_LAST history keeps only the newest ``depth`` of them.
    """
    if rate_hz <= 0 or max_solve_s <= 0 or margin < 1:
        raise ValueError(f"need rate > 0, solve time > 0, margin >= 1; got {rate_hz}, "
                         f"{max_solve_s}, {margin}")
    return max(MIN_QUEUE_DEPTH, math.ceil(rate_hz * max_solve_s * margin))


def queue_depth(cfg: Config) -> int:
    """The input queue depth the configuration asks for (IMU rate across the longest solve;
    feature queues use it too: they are slower, so it holds them for longer)."""
    return input_queue_depth(cfg["imu.rate_hz"], cfg["node.max_solve_s"],
                             cfg["node.queue_margin"])
