"""Stereo replays through the command line: ``vio-backend simulate --synthetic --stereo``,
with and without a fault, replayed with the stereo configuration.

- Mono and stereo replays of one source agree: the stereo bag replayed with one camera is
  the mono bag's run exactly, and with two cameras it is more accurate and metric.
- Faults, against the same seed's clean stereo run: outliers, wrong associations and
  left-right mismatches (the same id at an inconsistent depth) are gated; with cam1 dark
  the estimator goes on, on cam0 alone."""
from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import pytest

from vio_backend import cli
from vio_backend.core.config import default_config_path

pytestmark = pytest.mark.slow

STEREO_CONFIG = str(default_config_path("euroc_stereo.yaml"))
SEED = 3
FAULT_AT = 14.0
CASES = {
    "clean": [],
    "mono": None,  # the same command without --stereo, replayed with one camera
    "one camera": [],  # the stereo bag replayed with one camera
    "outliers": [f"outliers:fraction=0.1,start={FAULT_AT}"],
    "wrong-associations": [f"wrong-associations:fraction=0.05,start={FAULT_AT}"],
    "stereo-mismatches": [f"stereo-mismatches:fraction=0.1,start={FAULT_AT}"],
    "cam1-blackout": [f"camera-blackout:start={FAULT_AT},duration=5,camera=1"],
}


def _quiet(argv: list[str]) -> int:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return cli.main(argv)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, dict]:
    """metrics.json of every case."""
    root = tmp_path_factory.mktemp("stereo_replay")
    metrics = {}
    for name, faults in CASES.items():
        bag, out = root / f"{name.replace(' ', '_')}_bag", root / f"{name.replace(' ', '_')}_out"
        if name == "one camera":
            bag = root / "clean_bag"
        else:
            argv = ["simulate", str(bag), "--synthetic", "--duration", "24", "--seed",
                    str(SEED)] + ([] if faults is None else ["--stereo"])
            for fault in faults or []:
                argv += ["--fault", fault]
            assert _quiet(argv) == 0
        config = [] if name in ("mono", "one camera") else ["--config", STEREO_CONFIG]
        assert _quiet(["replay", str(bag), *config, "--out", str(out)]) == 0
        metrics[name] = json.loads((out / "metrics.json").read_text())
        metrics[name]["trajectory"] = (out / "trajectory.tum").read_text()
    return metrics


def test_the_stereo_bag_with_one_camera_is_the_mono_run(runs):
    assert runs["one camera"]["trajectory"] == runs["mono"]["trajectory"]
    assert runs["one camera"]["final_state"]["inputs"]["features_other_camera"] > 0


def test_stereo_is_more_accurate_and_metric_than_mono_on_the_same_source(runs):
    mono, stereo = runs["mono"], runs["clean"]
    print(f"mono ATE {mono['ate_rmse_m']:.4f} m, scale {100 * mono['scale_error']:+.2f} %; "
          f"stereo {stereo['ate_rmse_m']:.4f} m, {100 * stereo['scale_error']:+.2f} %")
    assert stereo["ate_rmse_m"] <= 0.8 * mono["ate_rmse_m"]
    assert abs(stereo["scale_error"]) <= 0.01
    assert stereo["num_keyframes"] == pytest.approx(mono["num_keyframes"], rel=0.1)


def test_the_clean_stereo_run_is_accurate(runs):
    clean = runs["clean"]
    assert clean["ate_rmse_m"] < 0.05
    assert abs(clean["scale_error"]) < 0.01
    assert clean["final_state"]["state"] == "tracking"


@pytest.mark.parametrize("name, bound", [("outliers", 1.5), ("wrong-associations", 1.5),
                                         ("stereo-mismatches", 1.3)])
def test_wrong_measurements_are_gated(runs, name, bound):
    clean, faulty = runs["clean"], runs[name]
    ratio = faulty["ate_rmse_m"] / clean["ate_rmse_m"]
    print(f"{name}: ATE {faulty['ate_rmse_m']:.4f} m, {ratio:.2f}x clean, scale "
          f"{100 * faulty['scale_error']:+.2f} %, rejected "
          f"{faulty['final_state']['estimator']['outliers_rejected']}")
    assert ratio <= bound
    assert abs(faulty["scale_error"]) < 0.02
    assert faulty["final_state"]["estimator"]["resets"] == 0
    assert faulty["final_state"]["estimator"]["outliers_rejected"] > clean["final_state"][
        "estimator"]["outliers_rejected"]


def test_with_cam1_dark_the_estimator_goes_on_with_cam0(runs):
    """5 s of cam0 alone: no reset, every keyframe, and an error bounded by the mono
    run's (the dark stretch is a mono one, with the switch in and out of it)."""
    clean, dark, mono = runs["clean"], runs["cam1-blackout"], runs["mono"]
    print(f"cam1 dark 5 s: ATE {dark['ate_rmse_m']:.4f} m, "
          f"{dark['ate_rmse_m'] / clean['ate_rmse_m']:.2f}x clean stereo, "
          f"{dark['ate_rmse_m'] / mono['ate_rmse_m']:.2f}x mono")
    assert dark["final_state"]["state"] == "tracking"
    assert dark["final_state"]["estimator"]["resets"] == 0
    assert dark["num_keyframes"] >= 0.9 * clean["num_keyframes"]
    assert dark["ate_rmse_m"] <= 1.5 * mono["ate_rmse_m"]
    assert abs(dark["scale_error"]) <= 0.01
