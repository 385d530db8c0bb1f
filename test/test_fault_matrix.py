"""The fault matrix: every fault of ``vio_backend.sim.faults`` on two inputs and two seeds,
written by ``vio-backend simulate`` and replayed by ``vio-backend replay``, both through
``vio_backend.cli.main``, and judged against what the robustness work item promises.

Inputs:

- synthetic 24 s recordings (3 s of rest, then motion), faults at 14 s, after about 10 s
  of tracking; the seed changes the whole recording and the samples a fault hits;
- a 40 s cut of the bundled EuRoC-based bag from 12 s (about 7 s on the floor, lift-off
  7.3 s into the cut), faults at 22 s; the seed changes which samples and features a
  random fault hits, and for the interval faults the two seeds use two lengths from the
  work item's range (the seed cannot change a deterministic fault on a fixed bag).

Every input is also replayed without a fault: the clean run is the reference for the ATE
ratios and for how long the estimator needs to start. Each bag is built and replayed once
and shared by all tests (``Matrix``); the jobs run in worker processes, two at a time on
two cores, each calling the command line's ``main`` in the worker itself.

Times are "stream time": seconds from the bag's first message along the order it is
delivered in. For every bag but the looped one that is the stamp minus the first stamp;
after a time jump the stamps start over, so keyframes of the second pass are moved by the
log-time shift ``faults.json`` records.
"""
from __future__ import annotations

import io
import json
import math
import os
import time
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest

from vio_backend import cli, replay
from vio_backend.core.config import load_config
from vio_backend.core.estimator import Estimator, KeyframeOutput
from vio_backend.core.types import TrackingState
from vio_backend.eval.metrics import ate
from vio_backend.io.bag import BagError, BagWriter, bag_summary, read_logged, read_messages
from vio_backend.io.groundtruth import Trajectory
from vio_backend.io.inputs import InputAdapter
from vio_backend.io.messages import odometry_from_msg, posestamped_to_pose
from vio_backend.replay import ReplayResult, run_replay, trajectory_of
from vio_backend.sim.faults import FAULTS_FILE, read_fault_record

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "mh01_features"
NS = 1e9
CFG = load_config(None)  # the parameters `vio-backend replay` runs with
SEEDS = (1, 2)
TRACKING = TrackingState.TRACKING
# A trajectory "covers" the time between two keyframes up to this far apart: keyframes
# come at least every keyframe.max_interval_s (0.3 s) while images arrive.
HOLE_S = 0.5
RECOVERY_S = 2.0  # the work item: back to TRACKING within 2 s of a fault's end
MIN_COVERAGE = 0.9


@dataclass(frozen=True)
class Source:
    """One input of the matrix: the simulate arguments that make it, and where faults go."""

    name: str
    argv: tuple[str, ...]
    fault_at: float
    # interval faults, (seed 1, seed 2) [s]: both ends of the work item's ranges
    gap_s: tuple[float, float]
    blackout_s: tuple[float, float]


SYNTHETIC = Source("synthetic", ("--synthetic", "--duration", "24"), 14.0,
                   gap_s=(0.1, 0.5), blackout_s=(0.5, 2.0))
# A 3 s blackout in a 24 s synthetic run would leave less than 90 % covered by design, so
# the longest blackout and gap are on the 40 s cut.
CUT = Source("bundled", ("--from-bag", str(BUNDLED), "--start-offset", "12",
                         "--duration", "40"), 22.0, gap_s=(0.3, 1.0), blackout_s=(1.0, 3.0))
SOURCES = (SYNTHETIC, CUT)

FAULTS = ("imu-nan", "feature-nan", "imu-duplicates", "imu-reorder", "imu-gap",
          "camera-blackout", "outliers", "wrong-associations", "outliers+wrong-associations",
          "track-switches", "frame-drop",
          "malformed", "time-jump", "imu-spike", "imu-spike-plausible", "truncate", "corrupt")
FILE_FAULTS = ("truncate", "corrupt")
DATA_FAULTS = tuple(f for f in FAULTS if f not in FILE_FAULTS)
RECOVERING_FAULTS = ("imu-gap", "camera-blackout", "imu-spike", "imu-spike-plausible")
# (time-jump: own test). "imu-spike" (+60 m/s^2 on every axis, |a| ~ 110) is beyond the
# sensor's range and refused sample by sample; the plausible one (+25, |a| ~ 47, within
# range) is refused as a burst no airframe flies (imu.max_platform_acc). Either way what
# is left is an IMU gap. The divergence checks themselves are tested in test_estimator.


def fault_args(fault: str, source: Source, seed: int) -> tuple[str, ...]:
    """The --fault options of one matrix row."""
    at = source.fault_at
    second = seed == SEEDS[1]  # picks the second value of the (seed 1, seed 2) pairs
    window = f"start={at}"
    return {
        "imu-nan": (f"imu-nan:{window}",),
        "feature-nan": (f"feature-nan:{window}",),
        "imu-duplicates": (f"imu-duplicates:{window}",),
        "imu-reorder": (f"imu-reorder:{window}",),
        "imu-gap": (f"imu-gap:start={at},duration={source.gap_s[second]}",),
        "camera-blackout": (f"camera-blackout:start={at},duration={source.blackout_s[second]}",),
        "outliers": (f"outliers:{window}",),
        "wrong-associations": (f"wrong-associations:{window}",),
        "outliers+wrong-associations": (f"outliers:{window}", f"wrong-associations:{window}"),
        "track-switches": (f"track-switches:{window}",),
        "frame-drop": (f"frame-drop:{window}",),
        "malformed": (f"malformed:{window}",),
        "time-jump": (f"time-jump:at={at}",),
        "imu-spike": (f"imu-spike:at={at}",),
        "imu-spike-plausible": (f"imu-spike:at={at},acc=25",),
        "truncate": (f"truncate:keep={0.9 if second else 0.6}",),
        "corrupt": (f"corrupt:offset={0.7 if second else 0.5}",),
    }[fault]


@dataclass(frozen=True)
class Case:
    fault: str
    source: Source
    seed: int

    @property
    def key(self) -> str:
        return f"{self.fault}-{self.source.name}-seed{self.seed}"

    @property
    def clean_key(self) -> str:
        # Without a fault the cut of the bundled bag does not depend on the seed.
        return clean_key(self.source, self.seed if self.source is SYNTHETIC else SEEDS[0])


def clean_key(source: Source, seed: int) -> str:
    return f"clean-{source.name}-seed{seed}"


CASES = [Case(f, s, seed) for f in FAULTS for s in SOURCES for seed in SEEDS]

# Cases the estimator does not pass yet: (test, case) -> what it does wrong, as observed.
# strict: a fix turns them into failures, so a mark cannot outlive its bug.
# None at the moment.
XFAIL: dict[tuple[str, str], str] = {}


def cases(test: str, faults: tuple[str, ...]) -> list[Any]:
    """pytest params of the cases of ``faults``: slow (they replay whole recordings), and
    the known estimator failures marked."""
    params = []
    for case in CASES:
        if case.fault not in faults:
            continue
        reason = XFAIL.get((test, case.key))
        marks = [pytest.mark.slow]
        if reason:
            marks.append(pytest.mark.xfail(strict=True, reason=reason))
        params.append(pytest.param(case, id=case.key, marks=marks))
    return params


# --------------------------------------------------------------------------- the jobs


@dataclass(frozen=True)
class Job:
    """Build one bag and replay it; optionally also in arrival order, and (``probe``) a
    direct feed that samples the IMU-rate covariance over the fault's interval."""

    key: str
    simulate: tuple[str, ...]
    arrival: bool = False
    probe: bool = False


@dataclass
class Run:
    """What one job produced (picklable: it comes back from a worker process)."""

    bag: Path
    out: Path
    t0_ns: int
    end_s: float | None            # stream time of the bag's last message (None: unreadable)
    truth: dict[str, Any]          # faults.json ({} for clean runs)
    code: int                      # exit code of `vio-backend replay`
    stderr: list[str]
    result: ReplayResult | None    # what run_replay returned inside the command
    arrival: ReplayResult | None = None
    probe: list[tuple[float, float]] = field(default_factory=list)  # (stream s, position σ)
    span: tuple[float, float] = (0.0, 0.0)  # wall-clock start and end of the job

    @property
    def metrics(self) -> dict[str, Any]:
        return json.loads((self.out / "metrics.json").read_text())

    @property
    def outputs(self) -> list[KeyframeOutput]:
        assert self.result is not None
        return self.result.outputs


@contextmanager
def captured_replays() -> Iterator[list[ReplayResult]]:
    """Keep what ``run_replay`` returns while the command line runs it."""
    results: list[ReplayResult] = []
    original = replay.run_replay

    def keep(*args: Any, **kwargs: Any) -> ReplayResult:
        result = original(*args, **kwargs)
        results.append(result)
        return result

    replay.run_replay = keep
    try:
        yield results
    finally:
        replay.run_replay = original


def _main(argv: list[str]) -> tuple[int, list[str]]:
    err = io.StringIO()
    with redirect_stdout(io.StringIO()), redirect_stderr(err):
        code = cli.main(argv)
    return code, err.getvalue().splitlines()


def _probe_covariance(bag: Path, t0_ns: int, window: tuple[float, float]
                      ) -> list[tuple[float, float]]:
    """Feed the bag in stamp order to a fresh estimator and sample the position σ of its
    IMU-rate propagation at every IMU sample inside ``window``."""
    estimator = Estimator(load_config(None))
    adapter = InputAdapter(estimator, warn=lambda text: None)
    samples = []
    for topic, _, t_ns, msg in read_messages(bag, ["/imu0", "/cam0/features"]):
        t = (t_ns - t0_ns) / NS
        if t > window[1]:
            break
        if topic == "/cam0/features":
            adapter.on_features(msg)
            continue
        adapter.on_imu(msg)
        if t >= window[0]:
            nav = estimator.imu_estimate()
            if nav is not None:
                samples.append((t, float(np.sqrt(np.trace(nav.pose_cov[3:, 3:])))))
    return samples


def execute(job: Job, root: Path) -> Run:
    """Build the bag with ``simulate`` and replay it with ``replay``, in this process."""
    started = time.time()
    bag, out = root / job.key / "bag", root / job.key / "out"
    code, err = _main(["simulate", str(bag), *job.simulate])
    if code != 0:
        raise RuntimeError(f"simulate {' '.join(job.simulate)} failed: {err}")
    truth = read_fault_record(bag) if (bag / FAULTS_FILE).exists() else {}
    try:
        summary = bag_summary(bag)
    except BagError:
        summary = None
    t0_ns = truth["t0_ns"] if truth else summary.start_ns
    end_s = None if summary is None else (summary.end_ns - t0_ns) / NS
    with captured_replays() as results:
        code, err = _main(["replay", str(bag), "--out", str(out), "--quiet"])
    run = Run(bag, out, t0_ns, end_s, truth, code, err, results[0] if results else None)
    if job.arrival:
        run.arrival = run_replay(bag, root / job.key / "arrival", load_config(None),
                                 stream=None, arrival_order=True)
    if job.probe:
        begin, end = truth["faults"][0]["interval_s"]
        run.probe = _probe_covariance(bag, t0_ns, (begin - 0.2, end))
    run.span = (started, time.time())
    return run


def jobs() -> list[Job]:
    out = [Job(clean_key(SYNTHETIC, seed), (*SYNTHETIC.argv, "--seed", str(seed)))
           for seed in SEEDS]
    out.append(Job(clean_key(CUT, SEEDS[0]), (*CUT.argv, "--seed", str(SEEDS[0]))))
    for case in CASES:
        argv = [*case.source.argv, "--seed", str(case.seed)]
        for fault in fault_args(case.fault, case.source, case.seed):
            argv += ["--fault", fault]
        out.append(Job(case.key, tuple(argv), arrival=case.fault == "imu-reorder",
                       probe=case.fault == "camera-blackout"))
    return out


class Matrix:
    """Every job, run once: in worker processes when there are cores for it (submitted
    all at once, collected when a test first asks), else here, on demand."""

    def __init__(self, root: Path, workers: int) -> None:
        self.root = root
        self._jobs = {job.key: job for job in jobs()}
        self._runs: dict[str, Run] = {}
        self._pool: ProcessPoolExecutor | None = None
        self._futures: dict[str, Future[Run]] = {}
        if workers > 1:
            # spawn: a forked copy of a process that already runs GTSAM is not safe
            self._pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"))
            self._futures = {key: self._pool.submit(execute, job, root)
                             for key, job in self._jobs.items()}

    def __getitem__(self, key: str) -> Run:
        if key not in self._runs:
            future = self._futures.get(key)
            self._runs[key] = (future.result() if future is not None
                               else execute(self._jobs[key], self.root))
        return self._runs[key]

    def case(self, case: Case) -> tuple[Run, Run]:
        """The faulty run and its clean reference."""
        return self[case.key], self[case.clean_key]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)

    def timeline(self) -> str:
        """When each job ran, relative to the first: where the file's runtime goes."""
        if not self._runs:
            return "fault matrix: no jobs ran"
        runs = sorted(self._runs.items(), key=lambda item: item[1].span)
        origin = runs[0][1].span[0]
        busy = sum(run.span[1] - run.span[0] for _, run in runs)
        lines = [f"fault matrix: {len(runs)} jobs, {busy:.0f} s of work in "
                 f"{max(run.span[1] for _, run in runs) - origin:.0f} s"]
        lines += [f"  {key}: {run.span[0] - origin:6.1f} .. {run.span[1] - origin:6.1f} s"
                  for key, run in runs]
        return "\n".join(lines)


@pytest.fixture(scope="module")
def matrix(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Matrix]:
    workers = int(os.environ.get("VIO_FAULT_MATRIX_WORKERS", min(os.cpu_count() or 1, 2)))
    built = Matrix(tmp_path_factory.mktemp("fault_matrix"), workers)
    yield built
    built.close()
    print("\n" + built.timeline())


# --------------------------------------------------------------------------- measures


def passes(run: Run) -> list[list[KeyframeOutput]]:
    """The keyframes split where their stamps jump back (one pass unless the bag loops)."""
    out: list[list[KeyframeOutput]] = [[]]
    for output in run.outputs:
        if out[-1] and output.estimate.t_ns < out[-1][-1].estimate.t_ns - NS / 2:
            out.append([])
        out[-1].append(output)
    return out


def stream_times(run: Run) -> list[tuple[float, KeyframeOutput]]:
    """(stream time, keyframe) of every keyframe, in delivery order."""
    shift = run.truth["faults"][0]["log_shift_ns"] if len(passes(run)) > 1 else 0
    timed = []
    for index, group in enumerate(passes(run)):
        for output in group:
            timed.append(((output.estimate.t_ns + index * shift - run.t0_ns) / NS, output))
    return timed


def coverage(times: list[float], end_s: float, excluded_s: float = 0.0) -> float:
    """Share of [first keyframe, end of the bag] minus ``excluded_s`` that the trajectory
    covers, a stretch between keyframes counting up to HOLE_S."""
    covered = sum(min(b - a, HOLE_S) for a, b in zip(times, times[1:]))
    covered += min(end_s - times[-1], HOLE_S)
    return covered / (end_s - times[0] - excluded_s)


def settled_tracking_s(timed: list[tuple[float, KeyframeOutput]], since_s: float
                       ) -> float | None:
    """Stream time of the first keyframe at or after ``since_s`` from which on every
    keyframe is TRACKING (None: the run never settles)."""
    after = [(t, o) for t, o in timed if t >= since_s]
    settled = None
    for t, output in reversed(after):
        if output.state != TRACKING:
            break
        settled = t
    return settled


def fault_end_s(run: Run) -> float:
    """Stream time at which the (first) fault of the run ends."""
    return run.truth["faults"][0]["interval_s"][1]


def ground_truth(run: Run) -> Trajectory:
    """The /groundtruth of a run's bag (one pass: not for a looped bag)."""
    poses = [posestamped_to_pose(m.msg) for m in read_messages(run.bag, ["/groundtruth"])]
    return Trajectory(np.array([p.t_ns for p in poses]), np.array([p.position for p in poses]),
                      np.array([p.quat_xyzw for p in poses]))


def positions(outputs: list[KeyframeOutput]) -> np.ndarray:
    return np.array([o.estimate.p_WB for o in outputs])


# --------------------------------------------------------------------------- clean runs


@pytest.mark.slow
@pytest.mark.parametrize("key", [clean_key(SYNTHETIC, s) for s in SEEDS] + [clean_key(CUT, 1)])
def test_clean_runs_track_to_the_end(matrix: Matrix, key: str):
    """The references: exit 0, tracking from take-off to the end, a sane ATE."""
    run = matrix[key]
    assert run.code == 0, run.stderr
    timed = stream_times(run)
    assert settled_tracking_s(timed, 0.0) is not None
    assert coverage([t for t, _ in timed], run.end_s) >= 0.98
    assert run.metrics["ate_rmse_m"] < 0.1


# --------------------------------------------------------------------------- every case


@pytest.mark.parametrize("case", cases("exit_code", FAULTS))
def test_exit_code(matrix: Matrix, case: Case):
    """0 for every data fault; a damaged file ends non-zero with a one-line reason, and a
    file damaged in the middle with exit 1 after writing what was computed."""
    run, _ = matrix.case(case)
    if case.fault in DATA_FAULTS:
        assert run.code == 0, run.stderr
        assert not [line for line in run.stderr if not line.startswith("warning: ")]
        return
    reasons = [line for line in run.stderr if not line.startswith("warning: ")]
    assert run.code != 0 and len(reasons) == 1, run.stderr
    if case.fault == "truncate":
        assert run.code == cli.EXIT_UNUSABLE and "truncated" in reasons[0]
    else:
        assert run.code == cli.EXIT_PARTIAL
        assert reasons[0].startswith("vio-backend: stopped early: ")
        metrics = run.metrics
        assert "unreadable after" in metrics["error"]
        assert metrics["num_keyframes"] == len(run.outputs) > 20
        lines = (run.out / "trajectory.tum").read_text().splitlines()
        assert len([line for line in lines if not line.startswith("#")]) == len(run.outputs)


def _numbers(value: Any, path: str = "") -> Iterator[tuple[str, Any]]:
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _numbers(item, f"{path}.{key}")
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from _numbers(item, f"{path}[{index}]")
    elif value is None or isinstance(value, (int, float)) and not isinstance(value, bool):
        yield path, value


@pytest.mark.parametrize("case", cases("finite", tuple(f for f in FAULTS if f != "truncate")))
def test_every_output_value_is_finite(matrix: Matrix, case: Case):
    """trajectory.tum, metrics.json and the odometry bag's poses and covariances. The
    metrics file stores a non-finite number as null, so a null is only accepted where a
    note says why (no ATE/RPE over a looped bag's repeated stamps)."""
    run, _ = matrix.case(case)
    rows = [line.split() for line in (run.out / "trajectory.tum").read_text().splitlines()
            if line and not line.startswith("#")]
    assert rows and np.all(np.isfinite(np.array(rows, dtype=float)))
    metrics = run.metrics
    nulls = {path for path, value in _numbers(metrics) if value is None}
    allowed = {".ate", ".ate_rmse_m", ".scale_error", ".rpe"} if metrics["notes"] else set()
    assert nulls <= allowed, (nulls, metrics["notes"])
    assert all(math.isfinite(v) for _, v in _numbers(metrics) if v is not None)
    odometry = [odometry_from_msg(m.msg) for m in read_messages(run.out / "odometry",
                                                                ["/vio/odometry"])]
    assert len(odometry) == len(run.outputs)
    for o in odometry:
        for values in (o.position, o.quat_xyzw, o.linear, o.angular, o.pose_cov, o.twist_cov):
            assert np.all(np.isfinite(values))


@pytest.mark.parametrize("case", cases("coverage", DATA_FAULTS))
def test_trajectory_covers_the_bag(matrix: Matrix, case: Case):
    """At least 90 % of the time from the first keyframe to the end of the bag has
    keyframes. After a time jump the estimator must wait for rest again: the time the
    clean run needs from the bag's start to its first keyframe is taken out, the rest of
    the hole counts against it."""
    run, clean = matrix.case(case)
    times = [t for t, _ in stream_times(run)]
    excluded = stream_times(clean)[0][0] if case.fault == "time-jump" else 0.0
    assert coverage(times, run.end_s, excluded) >= MIN_COVERAGE


@pytest.mark.parametrize("case", cases("recovery", RECOVERING_FAULTS))
def test_back_to_tracking_within_2_s(matrix: Matrix, case: Case):
    run, _ = matrix.case(case)
    end = fault_end_s(run)
    settled = settled_tracking_s(stream_times(run), end)
    print(f"{case.key}: back to TRACKING "
          f"{'never' if settled is None else f'{settled - end:.2f} s'} after the fault's end")
    assert settled is not None, f"never settles in TRACKING after {end:.1f} s"
    assert settled - end <= RECOVERY_S


ALMOST_CLEAN = 1.5  # see ate_bound


def ate_bound(case: Case, clean_ate: float, record: dict[str, Any]) -> tuple[float, str]:
    """The ATE a faulty run may reach, and why.

    - NaN/Inf, duplicates, reordering, malformed messages, dropped images (10 %, the
      keyframes then come from the next image): the estimator must see almost
      the clean input, and do as well as it does on any input that close. How well that
      is, is measured by benchmarks/sensitivity.py: dropping 0.2 % of the IMU samples of
      the bundled cut after 22 s (about 7 samples, placed by 10 seeds) gives 1.02-1.39x
      the clean ATE (median 1.13), 1 % gives 0.83-1.42x (median 1.19): the spread of
      discrete decisions (gates, track admission, relinearization) taken differently, the
      clean run near its low end. So 1.5x the clean run, just above that spread.
    - outliers, wrong associations, tracks that switch points: gated: 1.5x (the work
      item). A switch also shortens the track it hits: with 5 % of the tracks per image
      the tracker that loses them instead (``track-switches:follow=0``) costs 1.4-1.9x
      on these sources, so the bound holds only where the cut tracks still suffice.
    - IMU gap of T s: the motion inside it is unknown. The estimator bridges it assuming
      at most imu.gap_acc_sigma of unknown acceleration, 0.5 σ T² of position: the clean
      error plus that one sigma.
    - camera blackout of T s: IMU only, with an accelerometer bias known to about
      init.acc_bias_sigma: the clean error plus 0.5 σ T².
    - IMU spike of T s: the samples are garbage, so at best it is a gap of T s.
    """
    fault = case.fault
    if fault in ("outliers", "wrong-associations", "outliers+wrong-associations",
                 "track-switches"):
        return 1.5 * clean_ate, "1.5x clean (gated)"
    if fault in ("imu-gap", "imu-spike", "imu-spike-plausible"):
        duration = record["interval_s"][1] - record["interval_s"][0]
        allowed = 0.5 * CFG["imu.gap_acc_sigma"] * duration**2
        return clean_ate + allowed, f"clean + {allowed:.3f} m (unknown motion over {duration:g} s)"
    if fault == "camera-blackout":
        duration = record["interval_s"][1] - record["interval_s"][0]
        allowed = 0.5 * CFG["init.acc_bias_sigma"] * duration**2
        return clean_ate + allowed, f"clean + {allowed:.3f} m (IMU only for {duration:g} s)"
    return ALMOST_CLEAN * clean_ate, f"{ALMOST_CLEAN}x clean (the input is almost the clean one)"


@pytest.mark.parametrize("case", cases("ate", tuple(f for f in DATA_FAULTS
                                                    if f != "time-jump")))
def test_ate_within_the_bound(matrix: Matrix, case: Case):
    run, clean = matrix.case(case)
    clean_ate = clean.metrics["ate_rmse_m"]
    bound, why = ate_bound(case, clean_ate, run.truth["faults"][0])
    measured = run.metrics["ate_rmse_m"]
    print(f"{case.key}: ATE {measured:.4f} m, clean {clean_ate:.4f} m, "
          f"ratio {measured / clean_ate:.2f}, bound {bound:.4f} m ({why})")
    assert measured <= bound


# --------------------------------------------------------------------------- the rows


@pytest.mark.parametrize("case", cases("non_finite", ("imu-nan", "feature-nan")))
def test_non_finite_values_are_dropped_and_counted(matrix: Matrix, case: Case):
    """Every NaN/Inf sample or feature is dropped and counted in metrics.json."""
    run, _ = matrix.case(case)
    state = run.metrics["final_state"]
    record = run.truth["faults"][0]
    if case.fault == "imu-nan":
        assert state["imu_buffer"]["non_finite"] == record["messages"] > 0
        assert state["inputs"]["imu_refused"] == record["messages"]
    else:
        assert state["inputs"]["dropped_features"] == record["features"] > 0


@pytest.mark.parametrize("case", cases("duplicates", ("imu-duplicates",)))
def test_duplicated_samples_are_refused(matrix: Matrix, case: Case):
    """The original comes first and every copy is refused, so preintegration sees each
    interval once: the trajectory is the clean run's."""
    run, clean = matrix.case(case)
    record = run.truth["faults"][0]
    buffer = run.metrics["final_state"]["imu_buffer"]
    copies = record["identical"] + record["different"]
    assert copies > 0 and record["different"] > 0
    assert buffer["duplicates"] + buffer["out_of_order_dropped"] == copies
    assert len(run.outputs) == len(clean.outputs)
    np.testing.assert_allclose(positions(run.outputs), positions(clean.outputs), atol=1e-9)


@pytest.mark.parametrize("case", cases("reorder", ("imu-reorder",)))
def test_late_samples_are_put_back_in_order(matrix: Matrix, case: Case):
    """In stamp order the reader's buffer undoes a 50 ms delay: the clean trajectory.
    Fed in arrival order, every late sample is inserted in order or refused (never
    integrated twice or out of order), and the estimate stays within ALMOST_CLEAN x clean."""
    run, clean = matrix.case(case)
    record = run.truth["faults"][0]
    assert record["arrive_out_of_order"] > 0
    np.testing.assert_allclose(positions(run.outputs), positions(clean.outputs), atol=1e-9)
    assert run.metrics["final_state"]["imu_buffer"]["late_accepted"] == 0
    arrival = run.arrival
    assert arrival is not None and arrival.error is None
    buffer = arrival.metrics["final_state"]["imu_buffer"]
    assert buffer["late_accepted"] + buffer["out_of_order_dropped"] == record[
        "arrive_out_of_order"]
    clean_ate = clean.metrics["ate_rmse_m"]
    print(f"{case.key} in arrival order: ATE {arrival.metrics['ate_rmse_m']:.4f} m "
          f"({buffer['late_accepted']} late samples inserted, "
          f"{buffer['out_of_order_dropped']} refused), clean {clean_ate:.4f} m")
    assert arrival.metrics["ate_rmse_m"] <= ALMOST_CLEAN * clean_ate


@pytest.mark.parametrize("case", cases("gap", ("imu-gap",)))
def test_imu_gap_is_bridged_and_says_so(matrix: Matrix, case: Case):
    run, _ = matrix.case(case)
    record = run.truth["faults"][0]
    duration = record["interval_s"][1] - record["interval_s"][0]
    estimator = run.metrics["final_state"]["estimator"]
    # every gap of the matrix (up to 1 s) is within imu.max_bridge_s: no restart
    assert estimator["imu_gaps"] == 1 and estimator["imu_gap_restarts"] == 0
    said = [o.reason for o in run.outputs if o.reason.startswith("bridged an IMU gap of")]
    assert said, "no keyframe says it bridged an IMU gap"
    seconds = float(said[0].split("IMU gap of ")[1].split()[0])
    assert abs(seconds - duration) <= 0.02


@pytest.mark.parametrize("case", cases("blackout", ("camera-blackout",)))
def test_blackout_propagates_and_resumes_without_reset(matrix: Matrix, case: Case):
    """During the blackout the IMU-rate covariance grows; afterwards tracking resumes on
    the same graph: no reset, no restart; a blackout of a second or more is counted."""
    run, _ = matrix.case(case)
    begin, end = run.truth["faults"][0]["interval_s"]
    sigmas = [s for t, s in run.probe if begin <= t <= end]
    assert len(sigmas) > 10
    assert np.all(np.diff(sigmas) >= 0.0) and sigmas[-1] > sigmas[0]
    estimator = run.metrics["final_state"]["estimator"]
    assert estimator["resets"] == 0 and estimator["imu_gaps"] == 0
    # over a second without images: the keyframe after it is solved to convergence
    assert estimator["camera_gaps"] == int(end - begin >= 1.0)
    after = [(t, o) for t, o in stream_times(run) if t >= end]
    assert after and after[0][1].state == TRACKING and after[0][1].tracks_in_graph > 0
    assert not [o.reason for _, o in after if o.reason.startswith("recovering")]


@pytest.mark.parametrize("case", cases("gated", ("outliers", "wrong-associations",
                                                 "outliers+wrong-associations")))
def test_outliers_are_gated(matrix: Matrix, case: Case):
    run, clean = matrix.case(case)
    rejected = run.metrics["final_state"]["estimator"]["outliers_rejected"]
    assert rejected > clean.metrics["final_state"]["estimator"]["outliers_rejected"]


@pytest.mark.parametrize("case", cases("switches", ("track-switches",)))
def test_switched_tracks_are_left_out(matrix: Matrix, case: Case):
    """A track that slid onto another's feature reports that spot twice: one of the two
    is left out at every keyframe (the clean recordings have a few such pairs too)."""
    run, clean = matrix.case(case)
    left_out = run.metrics["final_state"]["estimator"]["features_duplicate"]
    before = clean.metrics["final_state"]["estimator"]["features_duplicate"]
    print(f"{case.key}: {left_out} duplicate features left out (clean {before}), "
          f"{run.truth['faults'][0]['switches']} switches")
    assert left_out > 10 * max(before, 1)


@pytest.mark.parametrize("case", cases("malformed", ("malformed",)))
def test_malformed_messages_follow_the_layout_rules(matrix: Matrix, case: Case):
    """Empty, unnamed and extra-channel clouds are read; the mismatched ones are dropped
    and counted, with at most one warning per 5 s of data."""
    run, _ = matrix.case(case)
    kinds = run.truth["faults"][0]["kinds"]
    assert min(kinds.values()) > 0
    inputs = run.metrics["final_state"]["inputs"]
    assert inputs["malformed_feature_messages"] == kinds["mismatched-lengths"]
    warned = [line for line in run.stderr if "feature message dropped" in line]
    window_s = run.end_s - case.source.fault_at
    assert 1 <= len(warned) <= 1 + window_s / 5.0


@pytest.mark.parametrize("case", cases("time_jump", ("time-jump",)))
def test_time_jump_resets_and_reinitializes(matrix: Matrix, case: Case):
    """A looped bag: one warning, one full reset, re-initialization at the rest the bag
    starts with (within the rest window plus 2 s of the jump), tracking again as soon as
    the clean run tracks after its start (plus 2 s), and the second pass as good as a
    fresh run (1.1x the clean ATE)."""
    run, clean = matrix.case(case)
    record = run.truth["faults"][0]
    warned = [line for line in run.stderr if "time jumped back" in line]
    assert len(warned) == 1
    state = run.metrics["final_state"]
    assert state["inputs"]["time_jumps"] == 1 and state["estimator"]["resets"] == 1
    first, second = passes(run)
    jump = (record["jump_log_ns"] - run.t0_ns) / NS
    timed = stream_times(run)
    restart = timed[len(first)][0]
    assert restart - jump <= CFG["init.rest_window_s"] + RECOVERY_S
    clean_timed = stream_times(clean)
    clean_tracking = settled_tracking_s(clean_timed, 0.0)
    settled = settled_tracking_s(timed, jump)
    assert settled is not None and settled - jump <= clean_tracking + RECOVERY_S
    reference = ground_truth(clean)
    clean_ate = clean.metrics["ate_rmse_m"]
    second_ate = ate(trajectory_of(second), reference).rmse_m
    print(f"{case.key}: re-initialized {restart - jump:.2f} s after the jump, tracking "
          f"after {settled - jump:.2f} s (clean: {clean_tracking:.2f} s); second pass ATE "
          f"{second_ate:.4f} m, clean {clean_ate:.4f} m")
    assert second_ate <= 1.1 * clean_ate


@pytest.mark.parametrize("case", cases("implausible", ("imu-spike", "imu-spike-plausible")))
def test_absurd_imu_bursts_are_refused(matrix: Matrix, case: Case):
    """A burst beyond the IMU's range, or within it but beyond what the airframe can do,
    is refused and counted; what is left is an IMU gap, recovered as one (the recovery and
    ATE tests check that) before the burst can drive the estimate away."""
    run, _ = matrix.case(case)
    state = run.metrics["final_state"]
    assert state["imu_buffer"]["implausible"] >= 50  # 0.3 s at 200 Hz, a few lost at cuts
    assert state["estimator"]["imu_gaps"] >= 1
    assert state["estimator"]["divergences"] == 0


# --------------------------------------------------------------------------- bad bags


@pytest.fixture(scope="module")
def short_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bag = tmp_path_factory.mktemp("short") / "bag"
    code, err = _main(["simulate", str(bag), "--synthetic", "--duration", "4",
                       "--features-per-frame", "30"])
    assert code == 0, err
    return bag


def _rewrite(source: Path, out: Path, topics: dict[str, tuple[str, str]] | None = None,
             extra: bool = False) -> Path:
    """A bag whose topics are ``topics`` (name -> (topic of ``source`` it copies, type);
    default: all of them as they are); ``extra`` adds an unknown topic."""
    summary = bag_summary(source)
    if topics is None:
        topics = {name: (name, info.msgtype) for name, info in summary.topics.items()}
    with BagWriter(out) as writer:
        for name, (_, msgtype) in topics.items():
            writer.add_topic(name, msgtype)
        if extra:
            writer.add_topic("/debug/text", "std_msgs/msg/String")
        text = writer.types.cls("std_msgs/msg/String")
        for item in read_logged(source, list(summary.topics)):
            for name, (origin, _) in topics.items():
                if origin == item.topic:
                    writer.write(name, item.log_ns, item.msg)
            if extra and item.topic == "/cam0/features":
                writer.write("/debug/text", item.log_ns, text(data="tracker says hello"))
    return out


def test_unknown_topics_are_ignored(short_bag: Path, tmp_path: Path):
    bag = _rewrite(short_bag, tmp_path / "extra", extra=True)
    code, err = _main(["replay", str(bag), "--out", str(tmp_path / "out"), "--quiet"])
    assert code == 0 and not err


def test_missing_topics_are_one_line_and_exit_2(short_bag: Path, tmp_path: Path):
    bag = _rewrite(short_bag, tmp_path / "renamed", {
        "/imu": ("/imu0", "sensor_msgs/msg/Imu"),
        "/cam0/features": ("/cam0/features", "sensor_msgs/msg/PointCloud")})
    code, err = _main(["replay", str(bag), "--out", str(tmp_path / "out"), "--quiet"])
    assert code == cli.EXIT_UNUSABLE and len(err) == 1 and "no /imu0 topic" in err[0]


def test_wrong_message_type_is_one_line_and_exit_2(short_bag: Path, tmp_path: Path):
    bag = _rewrite(short_bag, tmp_path / "retyped", {
        "/imu0": ("/imu0", "sensor_msgs/msg/Imu"),
        "/cam0/features": ("/imu0", "sensor_msgs/msg/Imu")})
    code, err = _main(["replay", str(bag), "--out", str(tmp_path / "out"), "--quiet"])
    assert code == cli.EXIT_UNUSABLE and len(err) == 1
    assert "/cam0/features has type sensor_msgs/msg/Imu, expected" in err[0]
