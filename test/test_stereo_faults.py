"""Stereo with faults, through the command line: ``vio-backend simulate --synthetic
--stereo`` with a fault, replayed with the stereo configuration, against the same seed's
clean stereo run. Outliers, wrong associations and left-right mismatches (the same id at
an inconsistent depth) are gated; with cam1 dark the estimator goes on, on cam0 alone."""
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
    root = tmp_path_factory.mktemp("stereo_faults")
    metrics = {}
    for name, faults in CASES.items():
        bag, out = root / f"{name}_bag", root / f"{name}_out"
        argv = ["simulate", str(bag), "--synthetic", "--duration", "24", "--seed", str(SEED),
                "--stereo"]
        for fault in faults:
            argv += ["--fault", fault]
        assert _quiet(argv) == 0
        assert _quiet(["replay", str(bag), "--config", STEREO_CONFIG, "--out", str(out)]) == 0
        metrics[name] = json.loads((out / "metrics.json").read_text())
    return metrics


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
    clean, dark = runs["clean"], runs["cam1-blackout"]
    ratio = dark["ate_rmse_m"] / clean["ate_rmse_m"]
    print(f"cam1 dark 5 s: ATE {dark['ate_rmse_m']:.4f} m, {ratio:.2f}x clean")
    assert dark["final_state"]["state"] == "tracking"
    assert dark["final_state"]["estimator"]["resets"] == 0
    assert dark["num_keyframes"] >= 0.9 * clean["num_keyframes"]
    assert ratio <= 1.5
