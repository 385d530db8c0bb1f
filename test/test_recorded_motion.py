"""A recorded flight's fitted motion: its derivatives are the motion's, its IMU is the one
the real sensor measured (where there is one), and a recording flown from it is
consistent with its own ground truth."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vio_backend.cli import main as cli_main
from vio_backend.core.config import Config
from vio_backend.core.geometry import rot_to_quat, so3_log
from vio_backend.io import euroc
from vio_backend.io.groundtruth import Trajectory
from vio_backend.sim.bag_maker import euroc_recording
from vio_backend.sim.features import TrackParams
from vio_backend.sim.recorded_motion import RecordedMotion, body_rate
from vio_backend.sim.trajectory import SyntheticTrajectory, regular_stamps

from shared_data import euroc_sequence


def _sampled(trajectory: SyntheticTrajectory, seconds: float, rate: float = 200.0):
    t = regular_stamps(trajectory.t0_ns, trajectory.t0_ns + round(seconds * 1e9), rate)
    state = trajectory.at(t)
    quats = np.array([rot_to_quat(R) for R in state.R_WB])
    return Trajectory(t, state.p_W, quats), state


def test_the_fit_of_a_known_flight_has_its_velocity_acceleration_and_body_rate():
    """Poses of the synthetic room flight (exact derivatives known), sampled at 200 Hz as
    a motion-capture system would: the fit's derivatives are the flight's."""
    truth, exact = _sampled(SyntheticTrajectory(), 30.0)
    motion = RecordedMotion.fit(truth)
    inner = slice(200, -200)  # a second from either end, where a spline is free
    fitted = motion.at(truth.t_ns[inner])
    assert np.abs(fitted.p_W - exact.p_W[inner]).max() < 1e-4
    assert np.abs(fitted.v_W - exact.v_W[inner]).max() < 2e-3
    assert np.sqrt(np.mean((fitted.a_W - exact.a_W[inner]) ** 2)) < 0.02
    assert np.abs(fitted.a_W - exact.a_W[inner]).max() < 0.15
    assert np.sqrt(np.mean((fitted.omega_B - exact.omega_B[inner]) ** 2)) < 2e-3
    assert np.abs(fitted.omega_B - exact.omega_B[inner]).max() < 0.02
    assert np.abs(exact.a_W[inner]).max() > 1.0 and np.abs(exact.omega_B[inner]).max() > 0.5


def test_body_rate_matches_numerical_differentiation_of_the_rotation():
    truth, _ = _sampled(SyntheticTrajectory(), 12.0)
    motion = RecordedMotion.fit(truth)
    h = 100_000  # 0.1 ms
    t = truth.t_ns[400:2000:37]
    before, after = motion.at(t - h), motion.at(t + h)
    numeric = np.array([so3_log(a.T @ b) for a, b in zip(before.R_WB, after.R_WB)]) / (2e-9 * h)
    np.testing.assert_allclose(motion.at(t).omega_B, numeric, atol=1e-6)
    # and the quaternion formula alone: rotation about z at 0.3 rad/s
    angle = 0.3 * np.linspace(0.0, 2.0, 5)
    q = np.stack([np.zeros(5), np.zeros(5), np.sin(angle / 2), np.cos(angle / 2)], axis=1)
    dq = 0.15 * np.stack([np.zeros(5), np.zeros(5), np.cos(angle / 2), -np.sin(angle / 2)], 1)
    np.testing.assert_allclose(body_rate(q, dq), np.tile([0.0, 0.0, 0.3], (5, 1)), atol=1e-12)


def test_a_sign_flip_of_the_recorded_quaternion_changes_nothing():
    truth, exact = _sampled(SyntheticTrajectory(), 12.0)
    flipped = truth.quats_xyzw.copy()
    flipped[1000:1500] *= -1.0  # the same rotations, as a recording may write them
    motion = RecordedMotion.fit(Trajectory(truth.t_ns, truth.positions, flipped))
    fitted = motion.at(truth.t_ns[200:-200])
    assert np.abs(fitted.omega_B - exact.omega_B[200:-200]).max() < 0.02


def test_a_jump_of_the_recorded_positions_is_not_flown():
    """A motion-capture glitch: every position from 15 s on is 10 cm off. Fitted as it is,
    that step would be an acceleration of tens of m/s²; the fit takes it out."""
    truth, exact = _sampled(SyntheticTrajectory(), 30.0)
    jumped = truth.positions.copy()
    jumped[3000:] += [0.1, 0.0, -0.05]
    motion = RecordedMotion.fit(Trajectory(truth.t_ns, jumped, truth.quats_xyzw))
    assert motion.stitched == 1
    fitted = motion.at(truth.t_ns[200:-200])
    assert np.abs(fitted.a_W - exact.a_W[200:-200]).max() < 0.15
    assert np.abs(fitted.p_W - exact.p_W[200:-200]).max() < 1e-3
    assert RecordedMotion.fit(truth).stitched == 0


def test_too_short_a_recording_is_refused_with_its_span():
    truth, _ = _sampled(SyntheticTrajectory(), 0.2)
    with pytest.raises(ValueError, match=r"spans 0\.20 s; fitting its motion needs at least"):
        RecordedMotion.fit(truth)
    motion = RecordedMotion.fit(_sampled(SyntheticTrajectory(), 2.0)[0])
    with pytest.raises(ValueError, match="outside the span"):
        motion.at(np.array([motion.t_end_ns + 1]))


def test_the_fitted_motion_is_what_the_real_imu_measured():
    """V1_01 has its IMU: the fit's body rate and specific force, against the real gyro and
    accelerometer (both averaged over 0.1 s, a constant offset taken out: the sensor's
    biases and the ground truth's tilt)."""
    folder = euroc_sequence("V1_01_easy")
    motion = RecordedMotion.fit(euroc.read_groundtruth(folder))
    t, gyro, acc = euroc.read_imu(folder)
    keep = (t >= motion.t0_ns + 2 * 10**9) & (t <= motion.t_end_ns - 2 * 10**9)
    t, gyro, acc = t[keep], gyro[keep], acc[keep]
    state = motion.at(t)
    specific = np.einsum("nji,nj->ni", state.R_WB, state.a_W - np.array([0.0, 0.0, -9.81]))
    kernel = np.ones(21) / 21

    def averaged(x: np.ndarray) -> np.ndarray:
        return np.stack([np.convolve(x[:, i], kernel, mode="valid") for i in range(3)], 1)

    for real, fitted, bound, moving in ((gyro, state.omega_B, 0.02, 0.08),
                                        (acc, specific, 0.15, 0.1)):
        difference = averaged(real) - averaged(fitted)
        rms = np.sqrt(np.mean((difference - difference.mean(axis=0)) ** 2, axis=0))
        assert (rms < bound).all(), rms
        assert (np.std(averaged(real), axis=0) > moving).all()  # there was motion to match


def test_a_sequence_without_imu_is_flown_from_its_motion_and_agrees_with_its_truth():
    """V2_03 has ground truth only: without the option it is refused, saying what to do;
    with it, the noise-free part of the synthesized IMU integrates from the true state to
    the next true states (the truth written is the fitted motion, biases included)."""
    folder = euroc_sequence("V2_03_difficult")
    cfg = Config()
    with pytest.raises(ValueError, match="no imu0/data.csv.*--imu-from-groundtruth"):
        euroc_recording(folder, cfg, TrackParams(), seed=1, duration_s=5.0)
    recording = euroc_recording(folder, cfg, TrackParams(), seed=1, start_offset_s=30.0,
                                duration_s=5.0, imu_from_groundtruth=True)
    truth = recording.groundtruth
    assert truth.velocities is not None and truth.gyro_biases is not None
    assert np.array_equal(truth.t_ns, recording.imu_t_ns)
    assert len(recording.frames) >= 95 and recording.duration_s == pytest.approx(5.0, abs=0.01)
    # the true rate and specific force, back out of the samples: gyro − bias is the truth's
    # body rate up to the white noise (0.0024 rad/s at 200 Hz)
    R = truth.rotations()
    numeric = np.array([so3_log(a.T @ b) for a, b in zip(R[:-1], R[1:])]) / 0.005
    rate = recording.imu_gyro - truth.gyro_biases
    assert np.sqrt(np.mean((0.5 * (rate[:-1] + rate[1:]) - numeric) ** 2)) < 0.01
    assert np.abs(numeric).max() > 1.0  # V2_03 turns fast


def test_the_command_line_flies_a_sequence_from_its_motion(tmp_path: Path, capsys):
    folder = euroc_sequence("V2_03_difficult")
    out = tmp_path / "bag"
    assert cli_main(["simulate", str(out), "--euroc", str(folder), "--duration", "3",
                     "--imu-from-groundtruth"]) == 0
    assert (out / "metadata.yaml").is_file()
    assert "IMU (synthesized from the ground truth's motion)" in capsys.readouterr().out
    assert cli_main(["simulate", str(tmp_path / "b2"), "--synthetic",
                     "--imu-from-groundtruth"]) == 2
    assert "--imu-from-groundtruth needs --euroc" in capsys.readouterr().err
