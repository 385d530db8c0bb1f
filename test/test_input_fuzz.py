"""Fuzzing the input path: thousands of randomized IMU and feature messages (rosbags Jazzy
types, seeded, a bounded loop) interleaved with a cut of the bundled bag, handed to the
input adapter exactly as the replay and the node hand theirs.

Two bursts, each in a run of its own. On the floor, stamps also jump far back (a looped
bag), which resets the estimator: only at rest can it initialize again, and then the
clean take-off and flight must track as well as without the burst. In flight, stamps
only repeat or come late, so the estimator keeps tracking through the burst, with
random images of reused track ids between the real ones. In both, nothing may raise out
of the adapter, the last-resort guard must not be needed, and every estimate stays
finite.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

from vio_backend.core.config import Config
from vio_backend.core.estimator import Estimator, KeyframeOutput
from vio_backend.eval.metrics import ate
from vio_backend.io.bag import read_messages
from vio_backend.io.groundtruth import Trajectory
from vio_backend.io.inputs import InputAdapter
from vio_backend.io.messages import (VINS_FUSION_ORDER, VINS_MONO_ORDER, RosbagsTypes,
                                     posestamped_to_pose, stamp_to_ns)
from vio_backend.replay import trajectory_of

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "mh01_features"
TYPES = RosbagsTypes()
SEED = 13
START_S, DURATION_S = 10.0, 30.0  # from the bag's start: 9 s on the floor, then flight
FUZZ_PER_MESSAGE = 3.0             # mean fuzz messages after each real one in the burst
NS = 10**9
NON_FINITE = (math.nan, math.inf, -math.inf)


@dataclass(frozen=True)
class Burst:
    """Where the fuzz goes (seconds from the cut's start), whether its stamps may jump
    back in time, and the ATE bounds of the keyframes after it: a ratio to the run
    without fuzz (the estimator's run-to-run spread on near-identical inputs is up to
    1.4x) and an absolute bound."""

    name: str
    start_s: float
    end_s: float
    jumps: bool
    ate_ratio: float
    ate_bound_m: float


# On the floor: 0.043-0.079 m after the burst over seeds 1-6 and 13, 0.064 m without.
# In flight: 0.075 m (seed 13) and 0.091-0.140 m (seeds 1-3), 0.032 m without: images
# between the real ones put reused ids a few pixels off their true place, inside the
# gates, so the flight goes on from a degraded state; the bound is the launch test's.
BURSTS = (Burst("at rest", 1.0, 5.0, True, 1.6, 0.12),
          Burst("in flight", 12.0, 16.0, False, 6.0, 0.2))


def cut() -> tuple[list[tuple[str, Any]], Trajectory]:
    """The cut's IMU and feature messages in stamp order, and its ground truth."""
    messages, gt, t0 = [], [], None
    topics = ["/imu0", "/cam0/features", "/groundtruth"]
    for topic, _, t_ns, msg in read_messages(BUNDLED, topics):
        t0 = t_ns if t0 is None else t0
        if t_ns < t0 + START_S * NS:
            continue
        if t_ns > t0 + (START_S + DURATION_S) * NS:
            break
        if topic == "/groundtruth":
            gt.append(posestamped_to_pose(msg))
        else:
            messages.append((topic, msg))
    reference = Trajectory(np.array([g.t_ns for g in gt], dtype=np.int64),
                           np.array([g.position for g in gt]), np.array([g.quat_xyzw for g in gt]))
    return messages, reference


class Fuzzer:
    """Random messages built from the newest real ones (so ids and stamps are plausible
    where they are not broken on purpose)."""

    def __init__(self, seed: int, jumps: bool) -> None:
        self.rng = np.random.default_rng(seed)
        self.jumps = jumps
        self.last_imu: Any = None
        self.last_features: Any = None
        self.made = {"imu": 0, "features": 0}
        self.keyframes = 0  # keyframes made until the burst's end

    # ------------------------------------------------------------------ pieces
    def value(self, typical: float, spread: float) -> float:
        """Mostly plausible; sometimes non-finite, huge or zero."""
        r = self.rng.random()
        if r < 0.08:
            return float(self.rng.choice(NON_FINITE))
        if r < 0.12:
            return float(self.rng.choice([1e30, -1e30, 3e38, 0.0]))
        return float(typical + spread * self.rng.normal())

    def stamp(self, msg: Any, ahead: bool = False) -> Any:
        """The newest real stamp repeated, or moved back by a little or (with ``jumps``)
        by a lot; with ``ahead`` sometimes a little after it, before the next real image,
        so that the estimator takes the message as an image of its own."""
        t_ns = stamp_to_ns(msg.header.stamp)
        r = self.rng.random()
        if ahead and r < 0.3:
            shift = -int(self.rng.uniform(0.001, 0.045) * NS)
        elif r < 0.5:
            shift = 0
        elif r < 0.995 or not self.jumps:
            shift = int(self.rng.uniform(0.0, 0.4) * NS)  # late, not a jump
        elif r < 0.998:
            shift = int(self.rng.uniform(0.6, 3.0) * NS)  # a jump back in time
        else:
            shift = t_ns  # stamp zero
        sec, nanosec = divmod(t_ns - shift, NS)
        return replace(msg.header, stamp=replace(msg.header.stamp, sec=sec, nanosec=nanosec))

    # ------------------------------------------------------------------ IMU
    def imu(self) -> Any:
        self.made["imu"] += 1
        msg = self.last_imu
        vec = type(msg.linear_acceleration)
        acc = vec(x=self.value(9.8, 1.0), y=self.value(0.0, 1.0), z=self.value(0.0, 1.0))
        gyro = vec(x=self.value(0.0, 0.1), y=self.value(0.0, 0.1), z=self.value(0.0, 0.1))
        q = replace(msg.orientation, x=self.value(0, 1), w=self.value(1, 1))
        cov = np.array([self.value(0.0, 1.0) for _ in range(9)])
        return replace(msg, header=self.stamp(msg), linear_acceleration=acc,
                       angular_velocity=gyro, orientation=q, orientation_covariance=cov,
                       angular_velocity_covariance=cov.copy(),
                       linear_acceleration_covariance=cov.copy())

    # ------------------------------------------------------------------ features
    def count(self) -> int:
        r = self.rng.random()
        if r < 0.1:
            return 0
        if r < 0.2:
            return 1
        if r < 0.97:
            return int(self.rng.integers(2, 250))
        return int(self.rng.integers(5_000, 20_000))  # huge

    def ids(self, n: int) -> np.ndarray:
        """Real track ids (reused across frames) drawn with replacement (duplicates),
        mixed with new, negative, fractional, huge and non-finite ones."""
        real = np.asarray(self.last_features.channels[0].values, dtype=float)
        ids = self.rng.choice(real, n) if len(real) else np.zeros(n)
        r = self.rng.random(n)
        ids[r < 0.15] = self.rng.integers(0, 10**6, int(np.sum(r < 0.15)))
        odd = r > 0.9
        ids[odd] = self.rng.choice([-1.0, 2.5, 1e30, 2.0**60, *NON_FINITE], int(odd.sum()))
        return ids

    def column(self, name: str, n: int, ids: np.ndarray) -> np.ndarray:
        if name == "id":
            return ids
        if name == "camera_id":
            values = self.rng.integers(0, 8, n).astype(float)
            values[self.rng.random(n) < 0.5] = 0.0
        elif name in ("u", "v"):
            values = self.rng.uniform(-100.0, 900.0, n)
        else:
            values = self.rng.normal(0.0, 0.5, n)
        bad = self.rng.random(n) < 0.05
        values[bad] = self.rng.choice([*NON_FINITE, 1e30], int(bad.sum()))
        return values

    def features(self) -> Any:
        self.made["features"] += 1
        msg = self.last_features
        n = self.count()
        ids = self.ids(n)
        r = self.rng.random()
        if r < 0.3:   # named, in any order, some optional channels left out or doubled
            names = [c for c in VINS_FUSION_ORDER
                     if c == "id" or self.rng.random() < 0.8]
            if self.rng.random() < 0.05:
                names.append(str(self.rng.choice(names)))
            names = list(self.rng.permutation(names)) + (["intensity"] if r < 0.05 else [])
        elif r < 0.55:
            names = [""] * 5
        elif r < 0.85:
            names = [""] * 6
        else:           # a channel count no layout has, or none at all
            names = [""] * int(self.rng.choice([0, 1, 3, 7]))
        layout = (VINS_MONO_ORDER if len(names) == 5 else VINS_FUSION_ORDER)
        channel_cls = type(msg.channels[0])
        channels = []
        for index, name in enumerate(names):
            role = name or (layout[index] if index < len(layout) else "intensity")
            values = self.column(role if role in VINS_FUSION_ORDER else "velocity_x", n, ids)
            if role == "id" and len(names) == 5 and not name:
                values = values * 2 + self.rng.integers(0, 2, n)  # as with n_cams 2
            if self.rng.random() < 0.05:  # lengths that disagree
                values = values[: max(n - int(self.rng.integers(1, 3)), 0)]
                if self.rng.random() < 0.5:
                    values = np.r_[values, np.zeros(3)]
            channels.append(channel_cls(name=str(name), values=TYPES.float32_seq(values)))
        point_cls = type(msg.points[0])
        xy = self.rng.normal(0.0, 0.4, (n, 2))
        reused = self.rng.random(n) < 0.5  # near where the real frame has its points
        if len(msg.points) and reused.any():
            real = np.array([(p.x, p.y) for p in msg.points])
            xy[reused] = real[self.rng.integers(0, len(real), int(reused.sum()))] + 0.01
        z = np.ones(n)
        for column in (xy[:, 0], xy[:, 1], z):
            bad = self.rng.random(n) < 0.05
            column[bad] = self.rng.choice([*NON_FINITE, 1e30], int(bad.sum()))
        points = [point_cls(x=float(a), y=float(b), z=float(c)) for (a, b), c in zip(xy, z)]
        return replace(msg, header=self.stamp(msg, ahead=True), points=points, channels=channels)

    def after(self, topic: str, msg: Any) -> list[tuple[str, Any]]:
        """A few random messages to follow the real one ``msg``."""
        if topic == "/imu0":
            self.last_imu = msg
        else:
            self.last_features = msg
        if self.last_imu is None or self.last_features is None:
            return []
        count = int(self.rng.poisson(FUZZ_PER_MESSAGE))
        return [("/imu0", self.imu()) if self.rng.random() < 0.5
                else ("/cam0/features", self.features()) for _ in range(count)]


def run(messages: list[tuple[str, Any]], fuzz: Fuzzer | None, burst: Burst | None,
        cfg: Config) -> tuple[list[KeyframeOutput], InputAdapter]:
    """The cut through an adapter, with the fuzzer's messages inside the burst window."""
    estimator = Estimator(cfg)
    adapter = InputAdapter(estimator, warn=lambda _: None)
    t0 = stamp_to_ns(messages[0][1].header.stamp)
    outputs: list[KeyframeOutput] = []

    def feed(topic: str, msg: Any) -> None:
        handle: Callable[[Any], list[KeyframeOutput]] = (
            adapter.on_imu if topic == "/imu0" else adapter.on_features)
        outputs.extend(handle(msg))

    for topic, msg in messages:
        feed(topic, msg)
        t = (stamp_to_ns(msg.header.stamp) - t0) / NS
        if fuzz is not None and burst is not None and burst.start_s <= t < burst.end_s:
            for item in fuzz.after(topic, msg):
                feed(*item)
            fuzz.keyframes = len(outputs)
    return outputs, adapter


def finite(output: KeyframeOutput) -> bool:
    e = output.estimate
    return all(np.all(np.isfinite(a)) for a in (e.p_WB, e.R_WB, e.v_W, e.bias_acc,
                                                e.bias_gyro, e.pose_cov, e.vel_cov))


def tail_ate(outputs: list[KeyframeOutput], reference: Trajectory, after_ns: int) -> float:
    trajectory = trajectory_of([o for o in outputs if o.estimate.t_ns > after_ns])
    return ate(trajectory, reference).rmse_m


@pytest.fixture(scope="module")
def clean() -> tuple[list[tuple[str, Any]], Trajectory, list[KeyframeOutput]]:
    messages, reference = cut()
    outputs, _ = run(messages, None, None, Config())
    return messages, reference, outputs


@pytest.mark.slow
@pytest.mark.parametrize("burst", BURSTS, ids=[b.name for b in BURSTS])
def test_randomized_messages_do_not_break_the_input_path(clean, burst: Burst):
    messages, reference, clean_outputs = clean
    fuzz = Fuzzer(SEED, burst.jumps)
    outputs, adapter = run(messages, fuzz, burst, Config())

    made = fuzz.made
    assert made["imu"] > 1000 and made["features"] > 1000  # thousands in all
    counters, estimator = adapter.counters, adapter.estimator
    assert counters.estimator_exceptions == 0  # the inputs were refused, not survived
    assert counters.malformed_feature_messages > 50 and counters.dropped_features > 1000
    assert counters.features_other_camera > 1000 and counters.imu_refused > 100
    assert (counters.time_jumps >= 1) == burst.jumps
    assert all(finite(o) for o in outputs)
    assert estimator.state.value == "tracking"
    assert np.all(np.isfinite(estimator.imu_estimate().p_WB))

    t0 = stamp_to_ns(messages[0][1].header.stamp)
    burst_end = t0 + int(burst.end_s * NS)
    after = [o for o in outputs if o.estimate.t_ns > burst_end]
    assert len(after) > 0.95 * sum(1 for o in clean_outputs if o.estimate.t_ns > burst_end)
    fuzzed = tail_ate(outputs, reference, burst_end)
    without = tail_ate(clean_outputs, reference, burst_end)
    print(f"{burst.name}: ATE after the burst {fuzzed:.3f} m, without it {without:.3f} m; "
          f"{made} fuzz messages; {fuzz.keyframes} keyframes until the burst's end; "
          f"{counters}; {estimator.stats}")
    assert fuzzed <= burst.ate_ratio * without and fuzzed <= burst.ate_bound_m
