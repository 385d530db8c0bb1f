"""The IMU buffer cuts windows exactly at keyframe stamps and refuses what GTSAM cannot take."""
import numpy as np
import pytest

from vio_backend.core.imu_buffer import ImuBuffer
from vio_backend.core.types import ImuSample

MS = 1_000_000


def _ramp_buffer(n=11, step=5 * MS):
    buf = ImuBuffer()
    for i in range(n):
        t = i * step
        buf.add(ImuSample(t, np.array([i, 0.0, 9.81]), np.array([0.0, 0.0, 0.1 * i])))
    return buf


def test_window_interpolates_at_cuts_and_tiles_time():
    buf = _ramp_buffer()
    t, acc, gyro = buf.window(7 * MS, 23 * MS)
    assert t[0] == 7 * MS and t[-1] == 23 * MS
    assert list(t[1:-1]) == [10 * MS, 15 * MS, 20 * MS]
    assert acc[0][0] == pytest.approx(1.4)  # linear between samples 1 (5 ms) and 2 (10 ms)
    assert gyro[-1][2] == pytest.approx(0.46)
    # consecutive windows share their cut, so the total integrated time is exact
    t2, _, _ = buf.window(23 * MS, 41 * MS)
    assert t2[0] == t[-1]
    assert np.all(np.diff(t) > 0) and np.all(np.diff(t2) > 0)


def test_window_on_sample_stamp_has_no_zero_interval():
    buf = _ramp_buffer()
    t, _, _ = buf.window(10 * MS, 20 * MS)
    assert list(t) == [10 * MS, 15 * MS, 20 * MS]
    assert np.all(np.diff(t) > 0)


def test_duplicates_non_finite_and_late_samples():
    buf = _ramp_buffer(5)
    assert not buf.add(ImuSample(10 * MS, np.zeros(3), np.zeros(3)))
    assert buf.counters.duplicates == 1
    assert not buf.add(ImuSample(21 * MS, np.array([np.nan, 0, 0]), np.zeros(3)))
    assert buf.counters.non_finite == 1
    # late but not yet integrated: inserted in order
    assert buf.add(ImuSample(12 * MS, np.zeros(3), np.zeros(3)))
    t, _, _ = buf.window(0, 20 * MS)
    assert list(t) == [0, 5 * MS, 10 * MS, 12 * MS, 15 * MS, 20 * MS]
    buf.consume_until(15 * MS)
    # older than the last cut: would be integrated twice, refused
    assert not buf.add(ImuSample(14 * MS, np.zeros(3), np.zeros(3)))
    assert buf.counters.late_accepted == 1
    assert buf.counters.out_of_order_dropped == 1
    assert buf.covers(20 * MS) and not buf.covers(21 * MS)


def test_a_sustained_burst_within_range_is_refused_with_its_start():
    """Each reading is within the sensor's range, but 50 ms of them average to 4 g more
    than gravity: the burst, including its first samples already buffered, goes."""
    buf = ImuBuffer(max_acc=80.0, max_platform_acc=30.0, gravity=9.81, window=10)
    for i in range(40):
        burst = 20 <= i < 30
        acc = np.array([9.81 + (40.0 if burst else 0.3 * (-1) ** i), 0.0, 0.0])
        buf.add(ImuSample(i * 5 * MS, acc, np.zeros(3)))
    t, acc, _ = buf.window(0, 39 * 5 * MS)
    assert np.abs(acc[:, 0] - 9.81).max() < 1.0  # no burst sample is left
    assert buf.counters.implausible >= 10
    assert buf.spacing_at(25 * 5 * MS) >= 10 * 5 * MS  # a gap where the burst was


def test_vibration_is_not_a_burst():
    rng = np.random.default_rng(0)
    buf = ImuBuffer(max_acc=80.0, max_platform_acc=30.0, gravity=9.81, window=10)
    for i in range(400):  # rotor vibration as on EuRoC's V1_01: ~1 m/s^2 per axis, peaks 10
        acc = np.array([9.81, 0.0, 0.0]) + rng.normal(0, 1.0, 3) + (10.0 if i % 37 == 0 else 0)
        assert buf.add(ImuSample(i * 5 * MS, acc, np.zeros(3)))
    assert buf.counters.implausible == 0
