"""Configuration: the shipped file matches the parameter table; bad values are refused by name."""
import numpy as np
import pytest

from vio_backend.core.config import (PARAMETERS, Config, ConfigError, default_config_path,
                                     load_config, parameters_from_yaml)


def test_shipped_euroc_yaml_holds_every_parameter():
    cfg = load_config(default_config_path())
    assert set(parameters_from_yaml(default_config_path().read_text())) == {
        p.name for p in PARAMETERS}
    assert cfg["imu.gyroscope_noise_density"] == pytest.approx(1.6968e-04)
    assert cfg.K[0, 0] == pytest.approx(458.654)
    assert np.allclose(cfg.T_BC[:3, 3], [-0.0216401454975, -0.064676986768, 0.00981073058949])


@pytest.mark.parametrize("name, value, text", [
    ("imu.gyroscope_noise_density", -1.0, "must be >= 0.0"),
    ("backend", "ekf", "unknown value 'ekf'"),
    ("camera.intrinsics", [458.0, 457.0, 367.0], "expected 4 numbers"),
    ("camera.pixel_sigma", "one", "expected a number"),
    ("camera.time_shift_s", 0.5, "must be <= 0.2"),
    ("tracks.max_features", 10.5, "expected an integer"),
    ("frames.publish_tf", 1, "expected true or false"),
    ("imu.gravity", float("nan"), "must be finite"),
    ("no.such.parameter", 1.0, "unknown parameter"),
])
def test_bad_values_are_refused_with_the_parameter_name(name, value, text):
    with pytest.raises(ConfigError) as err:
        Config({name: value})
    assert f"parameter '{name}'" in str(err.value)
    assert text in str(err.value)


def test_non_rigid_extrinsic_is_refused():
    T = np.eye(4)
    T[0, 0] = 2.0
    with pytest.raises(ConfigError, match="camera.T_BC.*not orthonormal"):
        Config({"camera.T_BC": T.ravel().tolist()})
    T = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ConfigError, match="reflection"):
        Config({"camera.T_BC": T.ravel().tolist()})


def test_relation_between_parameters_is_checked():
    with pytest.raises(ConfigError, match="keyframe.min_interval_s"):
        Config({"keyframe.min_interval_s": 1.0, "keyframe.max_interval_s": 0.5})


def test_a_post_solve_gate_tighter_than_the_join_gate_is_refused():
    with pytest.raises(ConfigError, match=r"'tracks.solved_gate_factor': must be >= 1.0"):
        Config({"tracks.solved_gate_factor": 0.9})


def test_missing_node_block_is_reported(tmp_path):
    path = tmp_path / "other.yaml"
    path.write_text("other_node:\n  ros__parameters:\n    backend: isam2\n")
    with pytest.raises(ConfigError, match="no 'vio_backend: ros__parameters:' block"):
        load_config(path)


def test_readme_documents_every_parameter():
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    missing = [p.name for p in PARAMETERS if f"`{p.name}`" not in readme]
    assert missing == []


def test_stereo_yaml_is_the_mono_one_with_two_cameras():
    mono = parameters_from_yaml(default_config_path().read_text())
    stereo = parameters_from_yaml(default_config_path("euroc_stereo.yaml").read_text())
    assert {k for k in mono if mono[k] != stereo[k]} == {"cameras.count"}
    cfg = load_config(default_config_path("euroc_stereo.yaml"))
    assert cfg["cameras.count"] == 2
    assert len(cfg.rig_T_BC) == 2
    # EuRoC's stereo baseline is about 11 cm
    assert np.linalg.norm(cfg.rig_T_BC[1][:3, 3] - cfg.rig_T_BC[0][:3, 3]) == pytest.approx(
        0.110, abs=0.002)
    assert cfg.camera_K(1)[0, 2] == pytest.approx(379.999)


def test_stereo_rig_without_baseline_is_refused():
    with pytest.raises(ConfigError, match="camera1.T_BC.*needs a baseline"):
        Config({"cameras.count": 2, "camera1.T_BC": Config()["camera.T_BC"]})
    Config({"camera1.T_BC": Config()["camera.T_BC"]})  # unused with one camera


def test_config_error_survives_pickling():
    import pickle

    error = pickle.loads(pickle.dumps(ConfigError("imu.gravity", "must be finite")))
    assert (error.name, error.reason) == ("imu.gravity", "must be finite")
    assert str(error) == "parameter 'imu.gravity': must be finite"


def test_stereo_with_jacobian_linearization_is_refused():
    with pytest.raises(ConfigError, match="tracks.linearization.*HESSIAN only"):
        Config({"cameras.count": 2, "tracks.linearization": "JACOBIAN_Q"})
