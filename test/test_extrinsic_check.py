"""The check of camera.T_BC's rotation against the images' and the gyro's turns
(``core.extrinsic_check``): its model on constructed turns, and end to end, an inverted
extrinsic (Kalibr's T_cam_imu given as T_BC) warned about by the replay and the node."""
from __future__ import annotations

import numpy as np
import pytest

from vio_backend.core.config import Config
from vio_backend.core.extrinsic_check import (MAX_UNEXPLAINED, ExtrinsicCheck, judge,
                                              residuals_deg)
from vio_backend.core.estimator import Estimator
from vio_backend.core.geometry import so3_exp
from vio_backend.io import messages as m
from vio_backend.ros.logic import NodeLogic
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import recording_messages, synthetic_recording
from vio_backend.sim.features import TrackParams

R_BC = Config().T_BC[:3, :3]
BIAS = np.array([0.004, -0.021, 0.078])  # rad/s, MH_01's gyro bias
TYPES = m.RosbagsTypes()


def turns(R_BC_true: np.ndarray, n: int = 15, seed: int = 0, noise_deg: float = 0.3):
    """Turns of 4-10° about random axes over 0.3-1 s: the gyro's rotation (bias
    included), the camera's (with noise), the span."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        span = rng.uniform(0.3, 1.0)
        R_B = so3_exp(axis * np.radians(rng.uniform(4.0, 10.0)))
        R_C = R_BC_true.T @ R_B @ R_BC_true @ so3_exp(rng.normal(size=3) * np.radians(noise_deg) / np.sqrt(3))
        out.append((R_B @ so3_exp(BIAS * span), R_C, span))
    return out


def test_the_fitted_gyro_bias_is_the_one_in_the_turns():
    residual, bias = residuals_deg(R_BC, turns(R_BC, noise_deg=0.0))
    np.testing.assert_allclose(bias, BIAS, atol=2e-4)
    assert residual.max() < 0.02


@pytest.mark.parametrize("configured, ok", [
    (R_BC, True),
    (R_BC.T, False),  # T_CB given
    (so3_exp(np.radians(3.0) * np.array([0.0, 0.6, 0.8])) @ R_BC, True),  # below what it sees
    (so3_exp(np.radians(30.0) * np.array([0.0, 0.6, 0.8])) @ R_BC, False),
    (so3_exp(np.radians(90.0) * np.array([1.0, 0.0, 0.0])) @ R_BC, False),  # axes swapped
])
def test_a_gross_error_of_the_rotation_is_refused(configured, ok):
    verdict = judge(configured, turns(R_BC))
    assert verdict.ok is ok
    assert (verdict.unexplained <= MAX_UNEXPLAINED) is ok
    if ok:
        assert "agrees" in verdict.message
    else:
        assert "disagrees with the images and the gyro" in verdict.message


def test_an_inverted_extrinsic_is_named():
    verdict = judge(R_BC.T, turns(R_BC))
    assert not verdict.ok and verdict.inverse_unexplained < 0.15
    assert "was T_CB (Kalibr's T_cam_imu) given?" in verdict.message
    assert "T_CB" not in judge(so3_exp(np.radians(90.0) * np.array([1.0, 0, 0])) @ R_BC,
                               turns(R_BC)).message


def test_a_check_without_turns_never_judges():
    check = ExtrinsicCheck(R_BC)
    assert check.verdict is None and check.last_t_ns is None


@pytest.fixture(scope="module")
def recording():
    return synthetic_recording(Config(), TrackParams(), seed=1, duration_s=12.0)


def test_the_estimator_judges_the_flight(recording):
    good = Estimator(Config())
    feed.run(good, recording)
    assert good.extrinsic_check.verdict is not None and good.extrinsic_check.verdict.ok
    assert good.extrinsic_check.verdict.unexplained < 0.12
    assert good.stats.extrinsic_check.startswith("camera.T_BC's rotation agrees")
    inverted = Estimator(Config({"camera.T_BC": np.linalg.inv(Config().T_BC).ravel().tolist()}))
    feed.run(inverted, recording)
    verdict = inverted.extrinsic_check.verdict
    assert verdict is not None and not verdict.ok and verdict.unexplained > 0.5


def test_the_node_warns_once_and_its_diagnostics_say_so(recording):
    cfg = Config({"camera.T_BC": np.linalg.inv(Config().T_BC).ravel().tolist()})
    warnings: list[str] = []
    logic = NodeLogic(cfg, TYPES, warn=warnings.append, wall_clock=lambda: 0.0)
    for item in recording_messages(recording, cfg, TYPES):
        if item.topic == "/imu0":
            logic.on_imu(item.msg)
        elif item.topic == "/cam0/features":
            logic.on_features(item.msg)
    told = [w for w in warnings if "camera.T_BC's rotation disagrees" in w]
    assert len(told) == 1 and "was T_CB" in told[0]
    report = logic.report()
    assert report.level >= 1 and "camera.T_BC looks wrong" in report.message
    assert dict(report.values)["extrinsic_check"] == logic.estimator.extrinsic_check.verdict.message
