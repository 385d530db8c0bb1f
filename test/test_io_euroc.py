"""EuRoC ASL folders: a tiny folder built here (always runs) and the shared real data."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shared_data import euroc_sequence
from vio_backend.io import euroc

CAM_YAML = """%YAML:1.0
sensor_type: camera
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""


def tiny_sequence(root: Path) -> Path:
    mav0 = root / "SEQ" / "mav0"
    for sub in ("imu0", "cam0", "state_groundtruth_estimate0"):
        (mav0 / sub).mkdir(parents=True)
    (mav0 / "imu0" / "data.csv").write_text(
        "#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n"
        "1403636579763556000,0.1,0.2,0.3,9.1,0.1,-2.4\n"
        "1403636579758555000,-0.1,0.15,0.03,8.1,-0.4,-2.4\n"   # out of order
        "1403636579763556000,0.1,0.2,0.3,9.1,0.1,-2.4\n")      # duplicate
    (mav0 / "cam0" / "data.csv").write_text(
        "#timestamp [ns],filename\n1403636579763556000,1403636579763556000.png\n")
    (mav0 / "state_groundtruth_estimate0" / "data.csv").write_text(
        "#timestamp, p_x, p_y, p_z, q_w, q_x, q_y, q_z\n"
        "1403636579763556000,1,2,3,1,0,0,0\n1403636579768556000,1,2,3.1,1,0,0,0\n")
    (mav0 / "cam0" / "sensor.yaml").write_text(CAM_YAML)
    return root / "SEQ"


def test_tiny_folder(tmp_path: Path) -> None:
    seq = tiny_sequence(tmp_path)
    t, gyro, acc = euroc.read_imu(seq)
    assert t.tolist() == [1403636579758555000, 1403636579763556000]
    np.testing.assert_array_equal(gyro[0], [-0.1, 0.15, 0.03])
    np.testing.assert_array_equal(acc[1], [9.1, 0.1, -2.4])
    assert euroc.read_camera_stamps(seq / "mav0").tolist() == [1403636579763556000]
    assert euroc.read_camera_stamps(seq, "cam1") is None
    gt = euroc.read_groundtruth(seq)
    assert len(gt) == 2 and gt.positions[1, 2] == 3.1


def test_sensor_yaml_with_opencv_directive(tmp_path: Path) -> None:
    info = euroc.read_sensor_yaml(tiny_sequence(tmp_path) / "mav0" / "cam0" / "sensor.yaml")
    assert info.sensor_type == "camera" and info.resolution == (752, 480)
    assert info.T_BS.shape == (4, 4) and info.T_BS[0, 3] == pytest.approx(-0.0216401454975)
    assert info.distortion_model == "radial-tangential"
    np.testing.assert_array_equal(info.intrinsics, [458.654, 457.296, 367.215, 248.375])


def test_not_a_sequence(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not an EuRoC ASL folder"):
        euroc.read_imu(tmp_path)
    with pytest.raises(ValueError, match="no such directory"):
        euroc.read_imu(tmp_path / "nope")


def test_real_mh01() -> None:
    seq = euroc_sequence("MH_01_easy")
    t, gyro, acc = euroc.read_imu(seq)
    assert len(t) == 36820 and np.all(np.diff(t) > 0)
    assert 9.7 < np.linalg.norm(acc, axis=1).mean() < 9.9
    gt = euroc.read_groundtruth(seq)
    assert len(gt) == 36382 and gt.velocities is None
    assert len(euroc.read_camera_stamps(seq)) == 3682
    imu = euroc.read_sensor_yaml(seq / "mav0" / "imu0" / "sensor.yaml")
    assert imu.gyroscope_noise_density == pytest.approx(1.6968e-04)
    assert imu.accelerometer_random_walk == pytest.approx(3.0e-3)


def test_real_full_state_groundtruth() -> None:
    gt = euroc.read_groundtruth(euroc_sequence("MH_04_difficult"))
    assert gt.velocities is not None and gt.acc_biases is not None
