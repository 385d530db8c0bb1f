"""The simulate command end to end: a small synthetic bag read back through bag.py, a short
EuRoC segment (shared data), and one-line failures."""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shared_data import euroc_sequence
from vio_backend.core.config import Config, render_yaml
from vio_backend.io import euroc
from vio_backend.io import messages as m
from vio_backend.io.bag import bag_summary, read_messages
from vio_backend.io.groundtruth import read_trajectory
from vio_backend.sim import command
from vio_backend.sim.bag_maker import TOPICS

UNUSABLE = command.EXIT_UNUSABLE


def simulate(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    return command.run(parser.parse_args(argv))


def test_synthetic_bag_round_trip(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "synthetic"
    assert simulate([str(out), "--synthetic", "--duration", "5", "--seed", "3",
                     "--features-per-frame", "50", "--outlier-fraction", "0.1"]) == 0
    summary_line = capsys.readouterr().out.strip()
    assert summary_line.startswith(f"wrote {out}: 5.0 s, 1001 IMU, 101 feature frames")
    assert "\n" not in summary_line

    summary = bag_summary(out)
    assert {name: t.msgtype for name, t in summary.topics.items()} == TOPICS
    counts = {name: t.count for name, t in summary.topics.items()}
    assert counts == {"/imu0": 1001, "/cam0/features": 101, "/cam0/camera_info": 101,
                      "/tf_static": 1, "/groundtruth": 1001}

    messages = list(read_messages(out, TOPICS))
    assert [x.t_ns for x in messages] == sorted(x.t_ns for x in messages)
    assert messages[0].topic == "/tf_static"
    (tf,) = m.transforms_from_msg(messages[0].msg)
    assert (tf.parent, tf.child) == ("imu0", "cam0")
    np.testing.assert_allclose(tf.T_parent_child, Config().T_BC, atol=1e-6)

    imu = [m.imu_from_msg(x.msg) for x in messages if x.topic == "/imu0"]
    assert all(x.msg.header.frame_id == "imu0" for x in messages if x.topic == "/imu0")
    assert 9.6 < imu[0].acc[0] < 10.0  # body x up, at rest
    frames = [m.features_from_msg(x.msg) for x in messages if x.topic == "/cam0/features"]
    assert all(p.dropped == 0 and len(p.frame) == 50 for p in frames)
    assert all(x.msg.header.frame_id == "cam0" for x in messages if x.topic == "/cam0/features")
    camera = m.camera_from_info(next(x.msg for x in messages if x.topic == "/cam0/camera_info"))
    np.testing.assert_allclose(camera.undistort(frames[10].uv), frames[10].frame.xy, atol=1e-6)
    poses = [m.posestamped_to_pose(x.msg) for x in messages if x.topic == "/groundtruth"]
    assert poses[0].frame_id == "world" and poses[0].t_ns == imu[0].t_ns


def test_same_seed_same_bag(tmp_path: Path) -> None:
    for name in ("a", "b"):
        assert simulate([str(tmp_path / name), "--synthetic", "--duration", "2",
                         "--no-imu-noise"]) == 0
    def content(name: str) -> list[tuple]:
        out = []
        for x in read_messages(tmp_path / name, ["/cam0/features", "/imu0"]):
            if x.topic == "/imu0":
                out.append((x.t_ns, x.msg.linear_acceleration.x))
            else:
                out.append((x.t_ns, x.msg.points[0].x, x.msg.channels[0].values[0]))
        return out

    read = [content("a"), content("b")]
    assert read[0] == read[1]


def test_euroc_segment(tmp_path: Path) -> None:
    folder = euroc_sequence("MH_01_easy")
    out = tmp_path / "mh01"
    assert simulate([str(out), "--euroc", str(folder), "--start-offset", "24",
                     "--duration", "4", "--seed", "1"]) == 0
    t_imu, gyro, _ = euroc.read_imu(folder)
    gt = euroc.read_groundtruth(folder)
    start = gt.t_ns[0] + 24 * 10**9
    imu = [m.imu_from_msg(x.msg) for x in read_messages(out, ["/imu0"])]
    assert start <= imu[0].t_ns < start + 10_000_000
    assert 3.99 < (imu[-1].t_ns - imu[0].t_ns) / 1e9 <= 4.0
    k = int(np.searchsorted(t_imu, imu[0].t_ns))
    np.testing.assert_array_equal(imu[0].gyro, gyro[k])  # the real IMU, untouched
    stamps = euroc.read_camera_stamps(folder)
    frames = [m.features_from_msg(x.msg).frame for x in read_messages(out, ["/cam0/features"])]
    assert all(f.t_ns in set(stamps.tolist()) for f in frames) and len(frames) == 80
    assert all(len(f) == 120 for f in frames)


def test_euroc_with_another_truth(tmp_path: Path) -> None:
    """--groundtruth: V1_01's vicon2gt re-estimate (20 Hz, full state) instead of the
    sequence's own truth, for the tracks and the /groundtruth topic."""
    folder = euroc_sequence("V1_01_easy")
    vicon2gt = folder / "extra" / "groundtruth_vicon2gt_openvins.csv"
    out = tmp_path / "v101"
    assert simulate([str(out), "--euroc", str(folder), "--groundtruth", str(vicon2gt),
                     "--start-offset", "10", "--duration", "3", "--seed", "1"]) == 0
    truth = read_trajectory(vicon2gt)
    written = [x for x in read_messages(out, ["/groundtruth"])]
    assert 59 <= len(written) <= 61  # 20 Hz, not the 200 Hz of state_groundtruth_estimate0
    pose = m.posestamped_to_pose(written[0].msg)
    k = int(np.searchsorted(truth.t_ns, pose.t_ns))
    assert truth.t_ns[k] == pose.t_ns
    np.testing.assert_allclose(pose.position, truth.positions[k], atol=1e-9)


def test_corridor_flight(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """--corridor cruises along world x, and the corridor around the path keeps features
    in view to the end (a room would be left after a few seconds)."""
    out = tmp_path / "corridor"
    assert simulate([str(out), "--synthetic", "--duration", "20", "--seed", "2", "--corridor",
                     "1.5", "--speed-scale", "0.05", "--rotation-scale", "0.1",
                     "--features-per-frame", "60"]) == 0
    capsys.readouterr()
    messages = list(read_messages(out, TOPICS))
    poses = [m.posestamped_to_pose(x.msg) for x in messages if x.topic == "/groundtruth"]
    travel = poses[-1].position - poses[0].position
    # 3 s still, a 4 s ramp (half its length at speed), then 13 s at 1.5 m/s
    assert abs(travel[0] - 1.5 * (2.0 + 13.0)) < 0.3 and np.abs(travel[1:]).max() < 0.3
    frames = [m.features_from_msg(x.msg) for x in messages if x.topic == "/cam0/features"]
    assert min(len(p.frame) for p in frames[-20:]) >= 50


def test_camera_and_imu_rates(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """--camera-rate sets the image rate, imu.rate_hz of --config the IMU's."""
    config = tmp_path / "rates.yaml"
    config.write_text(render_yaml({"imu.rate_hz": 400.0}))
    out = tmp_path / "rates"
    assert simulate([str(out), "--synthetic", "--duration", "2", "--camera-rate", "30",
                     "--config", str(config), "--features-per-frame", "20"]) == 0
    assert capsys.readouterr().out.startswith(f"wrote {out}: 2.0 s, 801 IMU, 61 feature frames")
    stamps = [x.t_ns for x in read_messages(out, ["/cam0/features"])]
    np.testing.assert_allclose(np.diff(stamps), 1e9 / 30, atol=1)


@pytest.mark.parametrize("argv, reason", [
    (["--euroc", "does-not-exist"], "does-not-exist: no such directory"),
    (["--synthetic", "--duration", "-1"], "--duration must be > 0"),
    (["--synthetic", "--outlier-fraction", "2"], "outlier_fraction must be in [0, 1)"),
    (["--synthetic", "--config", "missing.yaml"], "cannot read missing.yaml"),
    (["--synthetic", "--corridor", "0"], "--corridor must be > 0 m/s, got 0.0"),
    (["--synthetic", "--camera-rate", "0"], "camera rate must be > 0 Hz and at most the IMU's"),
    (["--euroc", "x", "--camera-rate", "30"], "--camera-rate needs --synthetic"),
    (["--synthetic", "--groundtruth", "gt.csv"], "--groundtruth needs --euroc"),
])
def test_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture, argv: list[str],
                   reason: str) -> None:
    assert simulate([str(tmp_path / "out")] + argv) == UNUSABLE
    err = capsys.readouterr().err.strip()
    assert reason in err and "\n" not in err
    assert not (tmp_path / "out").exists()


def test_a_reader_that_leaves_ends_the_command_quietly(tmp_path: Path) -> None:
    """`vio-backend ... | head`: the pipe closes before the summary line is written."""
    read, write = os.pipe()
    os.close(read)
    with os.fdopen(write, "wb") as stdout:
        done = subprocess.run([sys.executable, "-m", "vio_backend.cli", "simulate",
                               str(tmp_path / "bag"), "--synthetic", "--duration", "1"],
                              stdout=stdout, stderr=subprocess.PIPE, text=True, timeout=120)
    assert done.returncode == 141, done.stderr
    assert done.stderr == ""
    assert (tmp_path / "bag" / "metadata.yaml").is_file()


def test_existing_output(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "bag"
    out.mkdir()
    assert simulate([str(out), "--synthetic", "--duration", "1"]) == UNUSABLE
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert simulate([str(out), "--synthetic", "--duration", "1", "--overwrite"]) == UNUSABLE
    assert "is not a bag" in capsys.readouterr().err
    out.rmdir()
    assert simulate([str(out), "--synthetic", "--duration", "1"]) == 0
    assert simulate([str(out), "--synthetic", "--duration", "1", "--overwrite"]) == 0
