"""metrics.json is complete, strict JSON of plain values, and its summary says what matters."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from vio_backend.core.geometry import rot_to_quat, so3_exp
from vio_backend.core.types import TrackingState
from vio_backend.eval.metrics import ate
from vio_backend.eval.report import build_metrics, format_summary, to_plain, write_metrics

from vio_backend.io.groundtruth import Trajectory


def wobbly_loop(n: int = 600, noise: float = 0.0, seed: int = 0) -> Trajectory:
    """A 30 s, ~30 m 3D loop at 20 Hz; noise [m] perturbs the positions."""
    t = np.arange(n) * 0.05
    p = np.column_stack([3.0 * np.cos(0.2 * t), 2.0 * np.sin(0.2 * t), 1.0 + 0.3 * np.sin(t)])
    p += np.random.default_rng(seed).normal(0.0, noise, p.shape)
    q = np.array([rot_to_quat(so3_exp(np.array([0.05 * np.sin(s), 0.0, 0.2 * s]))) for s in t])
    return Trajectory(t_ns=1_403_636_579_763_555_584 + np.round(t * 1e9).astype(np.int64),
                      positions=p, quats_xyzw=q, velocities=None)


def assert_plain(value: Any) -> None:
    """Only the types json round-trips unchanged."""
    if isinstance(value, dict):
        for k, v in value.items():
            assert type(k) is str
            assert_plain(v)
    elif isinstance(value, list):
        for v in value:
            assert_plain(v)
    else:
        assert value is None or type(value) in (bool, int, float, str), type(value)
        assert not (type(value) is float and not math.isfinite(value))


def full_metrics() -> dict[str, Any]:
    final_state = {
        "state": TrackingState.TRACKING,
        "p_WB": np.array([0.1, 0.2, 0.3]),
        "bias_gyro": np.zeros(3, dtype=np.float32),
        "window_size": np.int64(10),
        "converged": np.bool_(True),
        "cov_diag": [np.float64(1e-4), float("nan")],
    }
    return build_metrics(num_keyframes=120, wall_time_s=np.float64(2.5), bag_duration_s=30.0,
                         keyframe_update_ms=np.linspace(1.0, 10.0, 120),
                         final_state=final_state, estimate=wobbly_loop(noise=0.02),
                         reference=wobbly_loop(), extra={"backend": "isam2"})


def test_metrics_hold_every_required_key_as_plain_json(tmp_path: Path) -> None:
    metrics = full_metrics()

    for key in ("ate_rmse_m", "ate", "rpe", "num_keyframes", "wall_time_s", "bag_duration_s",
                "realtime_factor", "keyframe_update_ms", "final_state", "notes", "backend"):
        assert key in metrics
    assert_plain(metrics)
    assert set(metrics["keyframe_update_ms"]) >= {"p50", "p95", "p99", "max"}
    assert metrics["realtime_factor"] == pytest.approx(12.0)
    assert metrics["final_state"]["state"] == "tracking"
    assert metrics["final_state"]["cov_diag"][1] is None
    assert metrics["notes"] == []

    expected = ate(wobbly_loop(noise=0.02), wobbly_loop(), align="se3")
    assert metrics["ate_rmse_m"] == pytest.approx(expected.rmse_m)
    assert metrics["ate"]["alignment"] == "se3"
    assert metrics["ate"]["num_matched"] == 600
    assert metrics["rpe"]["delta"] == 1.0 and metrics["rpe"]["trans_rmse_m"] > 0

    path = write_metrics(tmp_path / "out" / "metrics.json", metrics)
    text = path.read_text(encoding="utf-8")
    assert json.loads(text) == metrics
    assert text.index('"ate"') < text.index('"backend"') < text.index('"rpe"')  # sorted
    assert '\n  "ate_rmse_m"' in text  # indent 2


def test_metrics_without_ground_truth_say_why() -> None:
    metrics = build_metrics(num_keyframes=0, wall_time_s=0.0, bag_duration_s=None,
                            keyframe_update_ms=[], estimate=wobbly_loop())
    assert metrics["ate_rmse_m"] is None and metrics["ate"] is None and metrics["rpe"] is None
    assert metrics["realtime_factor"] is None
    assert metrics["keyframe_update_ms"]["p50"] is None
    assert any("no ground truth" in n for n in metrics["notes"])
    assert_plain(metrics)


def test_metrics_when_the_estimate_misses_the_ground_truth() -> None:
    gt = wobbly_loop()
    short = Trajectory(t_ns=gt.t_ns[:2], positions=gt.positions[:2],
                       quats_xyzw=gt.quats_xyzw[:2], velocities=None)
    metrics = build_metrics(num_keyframes=2, wall_time_s=1.0, bag_duration_s=30.0,
                            keyframe_update_ms=[3.0], estimate=short, reference=gt)
    assert metrics["ate_rmse_m"] is None
    assert any(n.startswith("ATE not computed: only 2") for n in metrics["notes"])


def test_extra_cannot_overwrite_built_in_keys() -> None:
    with pytest.raises(ValueError, match="ate_rmse_m"):
        build_metrics(num_keyframes=1, wall_time_s=1.0, bag_duration_s=1.0,
                      keyframe_update_ms=[1.0], extra={"ate_rmse_m": 0.0})


def test_to_plain_refuses_unknown_objects() -> None:
    with pytest.raises(TypeError, match="object"):
        to_plain({"x": object()})


def test_summary_names_the_headline_numbers(tmp_path: Path) -> None:
    metrics = full_metrics()
    summary = format_summary(metrics)
    lines = summary.splitlines()

    assert 4 <= len(lines) <= 8
    assert f"ATE  {metrics['ate_rmse_m']:.3f} m" in lines[0] and "SE(3)" in lines[0]
    assert lines[1].startswith("RPE ") and "per 1 m" in lines[1]
    assert "keyframes 120" in summary and "12.0x real time" in summary
    assert "p50 5.5 ms" in summary and "p99" in summary
    # Same text from the file read back.
    read_back = json.loads(write_metrics(tmp_path / "m.json", metrics).read_text())
    assert format_summary(read_back) == summary


def test_summary_of_a_run_without_ground_truth() -> None:
    summary = format_summary(build_metrics(num_keyframes=3, wall_time_s=2.0,
                                           bag_duration_s=4.0, keyframe_update_ms=[]))
    assert "ATE  n/a" in summary and "RPE  n/a" in summary
    assert "2.0x real time" in summary and "p50 n/a" in summary
    assert "note: no ground truth" in summary


def test_summary_gives_the_extrinsic_check_once_judged() -> None:
    def summary(check: str) -> str:
        return format_summary(build_metrics(
            num_keyframes=3, wall_time_s=2.0, bag_duration_s=4.0, keyframe_update_ms=[],
            final_state={"estimator": {"extrinsic_check": check}}))
    assert "extrinsic:" not in summary("")
    assert "extrinsic: camera.T_BC's rotation agrees" in summary(
        "camera.T_BC's rotation agrees with the images and the gyro (0.35 deg)")
