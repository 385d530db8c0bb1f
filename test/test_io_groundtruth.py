"""Trajectory files: format detection, exact stamps, interpolation, one-line errors."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vio_backend.core.geometry import quat_to_rot, rot_to_quat, so3_exp, so3_log
from vio_backend.io.groundtruth import (Trajectory, ns_to_seconds_text, parse_ns,
                                        read_trajectory, seconds_to_ns, write_tum)

EUROC_HEADER = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
                "q_RS_y [], q_RS_z []")
EUROC_ROWS = ("1403636580838556000,4.688319,-1.786938,0.783338,0.534108,-0.153029,-0.827383,"
              "-0.082152\n"
              "1403636580843555000,4.688177,-1.786770,0.787350,0.534640,-0.152990,-0.826976,"
              "-0.082863\n")
VICON2GT = (
    "#time(ns),px,py,pz,qw,qx,qy,qz,vx,vy,vz,bwx,bwy,bwz,bax,bay,baz\n"
    "1403715273262142976,0.878895,2.1834,0.948427,0.069433,-0.824237,-0.106942,-0.551702,"
    "0.00157587,0.00179383,-0.00231615,-0.00224703,0.0215352,0.0770299,-0.0180115,0.0659796,"
    "0.0309774\n"
    "1403715273312143104,0.878973,2.18348,0.948329,0.0694375,-0.824253,-0.106951,-0.551676,"
    "0.00176904,0.00157506,-0.00147218,-0.00224702,0.0215352,0.0770299,-0.0180079,0.0659832,"
    "0.0309754\n")


def test_exact_time_parsing() -> None:
    assert seconds_to_ns("1403636580.838556001") == 1403636580838556001
    assert seconds_to_ns("1.5e-9") == 2  # half to even
    assert seconds_to_ns("-0.000000001") == -1
    assert parse_ns("1403636579758555000") == 1403636579758555000
    assert parse_ns("1.40363657975856E+018") == 1403636579758560000
    assert ns_to_seconds_text(1403636580838556001) == "1403636580.838556001"
    assert ns_to_seconds_text(-1) == "-0.000000001"
    with pytest.raises(ValueError, match="not a time"):
        seconds_to_ns("abc")


def test_euroc_pose_only(tmp_path: Path) -> None:
    path = tmp_path / "data.csv"
    path.write_text(EUROC_HEADER + "\n" + EUROC_ROWS)
    traj = read_trajectory(path)
    assert len(traj) == 2 and traj.velocities is None
    assert traj.t_ns.dtype == np.int64 and traj.t_ns[0] == 1403636580838556000
    q = np.array([-0.153029, -0.827383, -0.082152, 0.534108])
    np.testing.assert_allclose(traj.quats_xyzw[0], q / np.linalg.norm(q))
    np.testing.assert_allclose(traj.positions[1], [4.688177, -1.786770, 0.787350])
    assert traj.duration_s == pytest.approx(0.004999)


def test_vicon2gt_full_state(tmp_path: Path) -> None:
    path = tmp_path / "groundtruth_vicon2gt.csv"
    path.write_text(VICON2GT)
    traj = read_trajectory(path)
    assert traj.t_ns[1] == 1403715273312143104
    np.testing.assert_allclose(traj.velocities[0], [0.00157587, 0.00179383, -0.00231615])
    np.testing.assert_allclose(traj.gyro_biases[1], [-0.00224702, 0.0215352, 0.0770299])
    np.testing.assert_allclose(traj.acc_biases[0], [-0.0180115, 0.0659796, 0.0309774])


def test_tum_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    t = 1403636580838556001 + np.cumsum(rng.integers(1, 10**8, 50))
    q = rng.normal(size=(50, 4))
    traj = Trajectory(t, rng.normal(size=(50, 3)), q / np.linalg.norm(q, axis=1, keepdims=True))
    path = tmp_path / "traj.tum"
    write_tum(path, traj)
    first_line = path.read_text().splitlines()[1]
    assert first_line.startswith(ns_to_seconds_text(t[0]) + " ")
    back = read_trajectory(path)
    np.testing.assert_array_equal(back.t_ns, t)
    np.testing.assert_allclose(back.positions, traj.positions, atol=1e-9)
    np.testing.assert_allclose(back.quats_xyzw, traj.quats_xyzw, atol=1e-8)


def test_interpolation() -> None:
    R0, R1 = so3_exp(np.array([0.1, 0.2, 0.3])), so3_exp(np.array([0.1, 0.2, 0.3 + 0.4]))
    traj = Trajectory(np.array([0, 1000]), np.array([[0.0, 0, 0], [1.0, 2.0, 3.0]]),
                      np.array([rot_to_quat(R0), -rot_to_quat(R1)]),  # sign must not matter
                      velocities=np.array([[0.0, 0, 0], [2.0, 0, 0]]))
    mid = traj.interpolate(np.array([0, 250, 1000]))
    np.testing.assert_allclose(mid.positions[1], [0.25, 0.5, 0.75])
    np.testing.assert_allclose(mid.velocities[1], [0.5, 0, 0])
    np.testing.assert_allclose(so3_log(R0.T @ quat_to_rot(mid.quats_xyzw[1])),
                               0.25 * so3_log(R0.T @ R1), atol=1e-12)
    np.testing.assert_allclose(quat_to_rot(mid.quats_xyzw[2]), R1, atol=1e-12)
    with pytest.raises(ValueError, match="outside the trajectory's span"):
        traj.interpolate(np.array([1001]))
    assert len(traj.between(1, 1000)) == 1


@pytest.mark.parametrize("text, reason", [
    ("", "no data rows"),
    ("# only a comment\n", "no data rows"),
    ("1 2 3\n", "3 columns, a TUM file has 8"),
    ("1,2,3,4,5,6,7,8,9\n", "9 columns, expected 8"),
    ("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", "not strictly increasing"),
    ("x 0 0 0 0 0 0 1\n", "not a time in seconds"),
    ("1 0 0 0 0 0 0 0\n", "quaternion of norm 0"),
    ("1 0 0 zero 0 0 0 1\n", "not a number"),
])
def test_unreadable_files(tmp_path: Path, text: str, reason: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(ValueError) as error:
        read_trajectory(path)
    assert reason in str(error.value) and "\n" not in str(error.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no such file"):
        read_trajectory(tmp_path / "nope.csv")
