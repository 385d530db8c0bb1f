"""The node's parameter declarations and start-up validation, without ROS: every
parameter of the table is declared with its description, range, read-only flag and
constraints, and bad values are refused naming the parameter."""
from __future__ import annotations

import array
import math

import numpy as np
import pytest

from vio_backend.core.config import PARAMETERS, SPECS, Config, ConfigError
from vio_backend.ros import parameters as rp


def test_every_parameter_is_declared_once_in_table_order():
    decls = rp.declarations()
    assert [d.name for d in decls] == [s.name for s in PARAMETERS]
    assert "use_sim_time" not in {d.name for d in decls}  # rclpy declares it itself


@pytest.mark.parametrize("spec", PARAMETERS, ids=lambda s: s.name)
def test_declaration_follows_the_spec(spec):
    d = rp.declaration(spec)
    assert d.description == spec.description and d.description
    assert d.read_only == spec.read_only
    assert d.default == spec.default
    expected_type = {bool: "bool", int: "integer", float: "double", str: "string",
                     list: "double_array"}[type(spec.default)]
    assert d.type == expected_type
    has_range = spec.min is not None or spec.max is not None
    if has_range and d.type == "double":
        lo, hi = d.float_range
        assert lo == (spec.min if spec.min is not None else -rp.FLOAT_MAX)
        assert hi == (spec.max if spec.max is not None else rp.FLOAT_MAX)
        assert math.isfinite(lo) and math.isfinite(hi)
        assert d.integer_range is None
    elif has_range and d.type == "integer":
        assert d.integer_range == (spec.min, spec.max)
        assert d.float_range is None
    else:
        assert d.float_range is None and d.integer_range is None
    if spec.choices:
        assert all(choice in d.additional_constraints for choice in spec.choices)
    if spec.length:
        assert f"{spec.length} numbers" in d.additional_constraints


def test_some_declarations_in_detail():
    by_name = {d.name: d for d in rp.declarations()}
    assert by_name["backend"].additional_constraints == "One of: isam2, fixed_lag."
    assert by_name["imu.gyroscope_noise_density"].float_range == (0.0, rp.FLOAT_MAX)
    assert by_name["tracks.max_features"].integer_range == (1, 2000)
    assert by_name["camera.T_BC"].type == "double_array"
    assert by_name["frames.publish_tf"].read_only is False
    assert by_name["imu.rate_hz"].read_only is True
    # defaults are copies: declaring must not let anyone mutate the table
    by_name["camera.intrinsics"].default.append(1.0)
    assert len(SPECS["camera.intrinsics"].default) == 4


def test_values_as_rclpy_returns_them_are_accepted():
    values = {d.name: d.default for d in rp.declarations()}
    # rclpy hands double arrays back as array.array('d')
    values["camera.T_BC"] = array.array("d", values["camera.T_BC"])
    values["camera.intrinsics"] = array.array("d", [460.0, 458.0, 367.0, 248.0])
    cfg = rp.config_from_parameters(values)
    assert cfg["camera.intrinsics"] == [460.0, 458.0, 367.0, 248.0]
    assert np.allclose(cfg.T_BC, Config().T_BC)


@pytest.mark.parametrize("name, value, text", [
    ("imu.accelerometer_noise_density", -0.1, "must be >= 0.0"),        # a negative sigma
    ("camera.pixel_sigma", -1.0, "must be >= 0.001"),
    ("backend", "ekf", "unknown value 'ekf'"),                           # an unknown backend
    ("camera.intrinsics", array.array("d"), "expected 4 numbers, got 0"),  # missing intrinsics
    ("camera.intrinsics", [0.0, 0.0, 367.0, 248.0], "focal lengths must be > 0"),
    ("camera.T_BC", array.array("d", np.diag([2.0, 1, 1, 1]).ravel()), "not orthonormal"),
    ("features.n_cams", 0, "must be >= 1"),
    ("node.max_solve_s", 0.0, "must be >= 0.01"),
])
def test_bad_values_are_refused_naming_the_parameter(name, value, text):
    values = {d.name: d.default for d in rp.declarations()}
    values[name] = value
    with pytest.raises(ConfigError) as err:
        rp.config_from_parameters(values)
    assert err.value.name == name
    assert text in str(err.value)
    assert f"parameter '{name}'" in str(err.value)


def test_unknown_overrides_are_found_and_rclpys_own_are_not():
    names = ["imu.gravity", "imu.gravty", "use_sim_time", "start_type_description_service",
             "qos_overrides./imu0.subscription.depth", "camera.Tbc"]
    assert rp.unknown_parameters(names) == ["camera.Tbc", "imu.gravty"]


def test_runtime_changes():
    cfg = Config()
    changed = rp.runtime_changes(cfg, {"frames.publish_tf": False, "use_sim_time": True})
    assert changed["frames.publish_tf"] is False
    assert rp.runtime_changes(cfg, {"use_sim_time": True}) is cfg
    with pytest.raises(ConfigError, match="'imu.gravity': is read-only"):
        rp.runtime_changes(cfg, {"imu.gravity": 9.8})
    with pytest.raises(ConfigError, match="node.path_max_poses"):
        rp.runtime_changes(cfg, {"node.path_max_poses": -1})


def test_queue_depth_holds_the_imu_of_the_longest_solve():
    assert rp.input_queue_depth(200.0, 2.0, 2.0) == 800
    assert rp.input_queue_depth(200.0, 0.3, 1.0) == 60
    assert rp.input_queue_depth(200.0, 0.301, 1.0) == 61  # rounded up, never down
    assert rp.input_queue_depth(10.0, 0.05, 1.0) == rp.MIN_QUEUE_DEPTH
    assert rp.queue_depth(Config()) == 800
    assert rp.queue_depth(Config({"imu.rate_hz": 400.0, "node.queue_margin": 1.5})) == 1200
    for bad in ((0.0, 1.0, 1.0), (200.0, 0.0, 1.0), (200.0, 1.0, 0.5)):
        with pytest.raises(ValueError):
            rp.input_queue_depth(*bad)
