"""``vio-backend replay`` end to end: the bundled EuRoC-based bag, its outputs, and one-line
refusals of unusable input."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from vio_backend import cli
from vio_backend.io.bag import read_messages
from vio_backend.io.groundtruth import read_trajectory, write_tum
from vio_backend.io.messages import odometry_from_msg

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "mh01_features"


@pytest.fixture(scope="module")
def bundled_replay(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay") / "mh01"
    code = cli.main(["replay", str(BUNDLED), "--out", str(out), "--quiet"])
    return code, out


def test_bundled_bag_replays_within_the_accuracy_bound(bundled_replay):
    code, out = bundled_replay
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["ate_rmse_m"] <= 0.10
    assert metrics["ate"]["coverage"] > 0.9
    assert metrics["realtime_factor"] > 1.0  # the 2x target is measured by benchmarks/
    state = metrics["final_state"]
    assert state["state"] == "tracking"
    assert state["estimator"]["solver_failures"] == 0
    # the bag starts on the floor: a rest start confirmed by the images, and only the
    # figures that apply to it (a moving start's alignment figures are left out)
    assert state["init_mode_used"] == "rest"
    assert set(state["init"]) == {"mode_used", "t_ns", "waited_s"}
    assert set(metrics["keyframe_update_ms"]) >= {"p50", "p95", "p99", "max"}
    for key in ("rpe", "num_keyframes", "wall_time_s", "realtime_factor"):
        assert metrics[key] is not None


def test_outputs_agree_with_each_other(bundled_replay):
    _, out = bundled_replay
    metrics = json.loads((out / "metrics.json").read_text())
    n = metrics["num_keyframes"]
    tum = read_trajectory(out / "trajectory.tum")
    assert len(tum) == n
    odometry = [odometry_from_msg(m.msg) for m in read_messages(out / "odometry",
                                                                ["/vio/odometry"])]
    assert len(odometry) == n
    assert [o.t_ns for o in odometry] == list(tum.t_ns)
    assert np.allclose([o.position for o in odometry], tum.positions, atol=1e-6)
    for o in odometry[::25]:
        assert (o.frame_id, o.child_frame_id) == ("odom", "base_link")
        for cov in (o.pose_cov, o.twist_cov):
            assert np.all(np.isfinite(cov))
            assert np.allclose(cov, cov.T)
            assert np.linalg.eigvalsh(cov).min() > 0
    png = (out / "trajectory.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def _run(argv, capsys):
    code = cli.main(argv)
    captured = capsys.readouterr()
    return code, captured.err.strip().splitlines()


def test_the_command_line_starts_without_the_simulator_s_spline_fitting():
    """Every command builds the simulate parser; scipy's interpolation, which only fitting
    a recorded motion needs, is imported when that runs (it took 0.4 s of each start)."""
    import subprocess
    import sys

    probe = ("import sys; from vio_backend import cli; cli.build_parser(); "
             "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))")
    loaded = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                            check=True, cwd=Path(cli.__file__).parents[1]).stdout.strip()
    assert loaded == "[]"


def test_missing_bag_is_one_line_and_exit_2(tmp_path, capsys):
    code, err = _run(["replay", str(tmp_path / "nope"), "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert len(err) == 1 and "no such file or directory" in err[0]


def test_corrupt_bag_is_one_line_and_exit_2(tmp_path, capsys):
    bag = tmp_path / "corrupt"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 8}\n")
    (bag / "corrupt_0.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 4)
    code, err = _run(["replay", str(bag), "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert len(err) == 1 and "not a readable bag" in err[0]


def test_bag_without_features_topic_is_refused(tmp_path, capsys):
    from vio_backend.io.bag import BagWriter
    from vio_backend.io.messages import imu_to_msg
    from vio_backend.core.types import ImuSample

    bag = tmp_path / "imu_only"
    with BagWriter(bag) as writer:
        writer.add_topic("/imu0", "sensor_msgs/msg/Imu")
        for i in range(10):
            sample = ImuSample(i * 5_000_000, np.array([0, 0, 9.81]), np.zeros(3))
            writer.write("/imu0", sample.t_ns, imu_to_msg(writer.types, sample))
    code, err = _run(["replay", str(bag), "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert len(err) == 1 and "no /cam0/features topic" in err[0]


def test_groundtruth_file_option(tmp_path, capsys):
    """A bag without /groundtruth scored against a TUM file given on the command line."""
    from vio_backend.sim import command
    import argparse

    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    bag = tmp_path / "synthetic"
    assert command.run(parser.parse_args([str(bag), "--synthetic", "--duration", "12",
                                          "--seed", "2"])) == 0
    gt = [(m.t_ns, m.msg) for m in read_messages(bag, ["/groundtruth"])]
    from vio_backend.io.groundtruth import Trajectory
    from vio_backend.io.messages import posestamped_to_pose

    poses = [posestamped_to_pose(msg) for _, msg in gt]
    traj = Trajectory(np.array([p.t_ns for p in poses]), np.array([p.position for p in poses]),
                      np.array([p.quat_xyzw for p in poses]))
    write_tum(tmp_path / "gt.tum", traj)
    code, _ = _run(["replay", str(bag), "--out", str(tmp_path / "o"), "--quiet",
                    "--groundtruth", str(tmp_path / "gt.tum")], capsys)
    assert code == 0
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["ate_rmse_m"] < 0.05
    code, err = _run(["replay", str(bag), "--out", str(tmp_path / "o2"),
                      "--groundtruth", str(tmp_path / "missing.tum")], capsys)
    assert code == 2 and len(err) == 1


def test_damaged_bag_writes_what_it_computed_and_exits_1(tmp_path, capsys):
    """Bytes damaged in the middle of the file: the replay keeps what it read before."""
    bag = tmp_path / "damaged"
    shutil.copytree(BUNDLED, bag)
    mcap = next(bag.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 4096] = bytes(4096)
    mcap.write_bytes(bytes(data))
    code, err = _run(["replay", str(bag), "--out", str(tmp_path / "o"), "--quiet"], capsys)
    assert code == 1
    assert err[-1].startswith("vio-backend: stopped early: ")
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["num_keyframes"] > 50
    assert "error" in metrics
    assert len(read_trajectory(tmp_path / "o" / "trajectory.tum")) == metrics["num_keyframes"]


def test_fixed_lag_replay_is_within_25_percent_of_isam2(bundled_replay, tmp_path):
    _, default_out = bundled_replay  # the default backend: the fixed-lag window
    out = tmp_path / "isam2"
    assert cli.main(["replay", str(BUNDLED), "--out", str(out), "--backend", "isam2",
                     "--quiet"]) == 0
    fixed = json.loads((default_out / "metrics.json").read_text())
    full = json.loads((out / "metrics.json").read_text())
    assert fixed["backend"] == "fixed_lag" and full["backend"] == "isam2"
    assert fixed["ate_rmse_m"] <= 1.25 * full["ate_rmse_m"]
    assert fixed["final_state"]["estimator"]["solver_failures"] == 0
    assert fixed["consistency"]["pose_nees_mean"] > 0
