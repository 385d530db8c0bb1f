"""The fixed-lag window: exact marginalization, a frozen first-estimate prior, nothing
counted twice, the gauge left unobserved, consistency and accuracy against iSAM2."""
import dataclasses

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from vio_backend.core.config import Config, ConfigError
from vio_backend.core.covariance import pose_cov_gtsam_to_ros
from vio_backend.core.estimator import Estimator
from vio_backend.core.fixed_lag_backend import FixedLagBackend, schur_prior
from vio_backend.core.track_factors import TrackFactors
from vio_backend.eval.consistency import PublishedPose, pose_nees
from vio_backend.eval.metrics import ate
from vio_backend.replay import trajectory_of
from vio_backend.sim import feed
from vio_backend.sim.bag_maker import synthetic_recording
from vio_backend.sim.features import StereoParams, TrackParams

pytestmark = pytest.mark.slow

FL = Config({"backend": "fixed_lag"})


def _linear_toy(rng, n_vars=5, dim=2, n_factors=9):
    """A random linear-Gaussian problem as nonlinear factors on vector variables."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in range(n_vars):
        values.insert(k, rng.normal(size=dim))
    for _ in range(n_factors):
        a, b = rng.choice(n_vars, size=2, replace=False)
        jac = gtsam.JacobianFactor(int(a), rng.normal(size=(3, dim)), int(b),
                                   rng.normal(size=(3, dim)), rng.normal(size=3),
                                   gtsam.noiseModel.Diagonal.Sigmas(rng.uniform(0.5, 2, 3)))
        graph.add(gtsam.LinearContainerFactor(jac, values))
    for k in range(n_vars):  # keep it well posed
        graph.add(gtsam.LinearContainerFactor(gtsam.JacobianFactor(
            k, np.eye(dim), np.zeros(dim), gtsam.noiseModel.Isotropic.Sigma(dim, 10.0)), values))
    return graph, values


def _information(factors, keys):
    g = gtsam.GaussianFactorGraph()
    for f in factors:
        g.push_back(f)
    ordering = gtsam.Ordering()
    for k in keys:
        ordering.push_back(k)
    return g.hessian(ordering)[0]


def test_marginalization_is_the_exact_schur_complement_not_conditioning():
    rng = np.random.default_rng(4)
    graph, values = _linear_toy(rng)
    marg, rest = [0, 2], [1, 3, 4]
    dense = _information([graph.linearize(values).at(i) for i in range(graph.size())], marg + rest)
    m = 2 * len(marg)
    L_mm, L_mr, L_rr = dense[:m, :m], dense[:m, m:], dense[m:, m:]
    exact = L_rr - L_mr.T @ np.linalg.solve(L_mm, L_mr)
    prior, separator = schur_prior(graph, values, marg)
    assert separator == rest
    ours = _information(prior, rest)
    assert np.allclose(ours, exact, atol=1e-9, rtol=0)
    conditioned = L_rr  # fixing the marginalized variables instead
    assert np.abs(conditioned - exact).max() > 1e-2


def _pose_chain_backend(cfg, n=6, stamps_s=None):
    """A chain of n poses, one a second (or at ``stamps_s``), each tied to the one before."""
    stamps_s = [float(k) for k in range(n)] if stamps_s is None else stamps_s
    backend = FixedLagBackend(cfg)
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), noise))
    values.insert(X(0), gtsam.Pose3())
    stamps = {X(0): stamps_s[0]}
    step = gtsam.Pose3(gtsam.Rot3.Rz(0.1), np.array([1.0, 0.0, 0.0]))
    backend.update(graph, values, stamps, [])
    for k in range(1, n):
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), step, noise))
        values = gtsam.Values()
        values.insert(X(k), backend.estimate.atPose3(X(k - 1)).compose(step))
        backend.update(graph, values, {X(k): stamps_s[k]}, [])
    return backend, noise


@pytest.mark.parametrize("fej, states", [(True, "landmarks"), (True, "all"), (False, "landmarks")])
def test_prior_keeps_its_linearization_point_and_jacobian(fej, states):
    """Marginalize once, then pull the separator with new measurements: with FEJ the
    prior's x0 and Jacobian stay as they were (also when the separator's own
    linearization point is frozen); the ablation relinearizes them."""
    cfg = Config({"backend": "fixed_lag", "fixed_lag.lag_s": 3.5, "fixed_lag.fej": fej,
                  "fixed_lag.fej_states": states})
    backend, noise = _pose_chain_backend(cfg, n=6)  # stamps 0..5: keys 0, 1 marginalized
    (slot, prior), = backend.prior_factors().items()
    x0 = gtsam.Values(backend.prior_points[slot])
    jacobian = prior.factor().jacobian()[0].copy()
    for _ in range(3):  # strong measurements that move x2, the separator; no marginalization
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose3(X(2), gtsam.Pose3(gtsam.Rot3.Rz(0.5), np.array([2.5, 0.5, 0.0])),
                                         gtsam.noiseModel.Isotropic.Sigma(6, 0.01)))
        backend.update(graph, gtsam.Values(), {}, [])
    moved = backend.estimate.atPose3(X(2))
    assert not moved.equals(x0.atPose3(X(2)), 0.1)  # the estimate did move
    (slot_after, prior_after), = backend.prior_factors().items()
    same_point = backend.prior_points[slot_after].atPose3(X(2)).equals(x0.atPose3(X(2)), 1e-12)
    same_jacobian = np.allclose(prior_after.factor().jacobian()[0], jacobian, atol=1e-12)
    if fej:
        assert slot_after == slot and same_point and same_jacobian
    else:
        assert not same_point and not same_jacobian


def test_lag_in_keyframes_bounds_the_window():
    cfg = Config({"backend": "fixed_lag", "fixed_lag.lag_keyframes": 4})
    backend, _ = _pose_chain_backend(cfg, n=10)
    assert sorted(gtsam.Symbol(k).index() for k in backend.window_keys) == [6, 7, 8, 9]


def test_a_bound_on_keyframes_shortens_a_window_by_time_only_when_it_is_reached():
    def window(lag_s, max_keyframes):
        cfg = Config({"backend": "fixed_lag", "fixed_lag.lag_s": lag_s,
                      "fixed_lag.max_keyframes": max_keyframes, "zupt.confirm_s": 0.2})
        backend, _ = _pose_chain_backend(cfg, n=10)  # one keyframe a second
        return sorted(gtsam.Symbol(k).index() for k in backend.window_keys)

    assert window(100.0, 4) == [6, 7, 8, 9]  # the bound
    assert window(2.5, 4) == [7, 8, 9]  # the time, shorter
    assert window(100.0, 0) == list(range(10))


def test_a_camera_gap_does_not_count_towards_the_lag():
    """Keyframes every 0.25 s, then none for 3 s (a camera blackout), then again: the
    window keeps a lag of seen time, so the keyframes before the gap leave one by one as
    new ones come, instead of all with the first keyframe after it."""
    cfg = Config({"backend": "fixed_lag", "fixed_lag.lag_s": 1.0, "zupt.confirm_s": 0.2})
    before = [0.25 * k for k in range(7)]  # 0 .. 1.5 s
    for after, expected in (([4.5], [2, 3, 4, 5, 6, 7]), ([4.5, 4.75, 5.0], [4, 5, 6, 7, 8, 9]),
                            ([4.5, 4.75, 5.0, 5.25, 5.5], [6, 7, 8, 9, 10, 11])):
        stamps = before + after
        backend, _ = _pose_chain_backend(cfg, n=len(stamps), stamps_s=stamps)
        assert sorted(gtsam.Symbol(k).index() for k in backend.window_keys) == expected
    # an interval within twice keyframe.max_interval_s is not a gap
    slow = Config({"backend": "fixed_lag", "fixed_lag.lag_s": 2.5,
                   "keyframe.max_interval_s": 1.0, "zupt.confirm_s": 0.2})
    backend, _ = _pose_chain_backend(slow, n=6, stamps_s=[0.0, 1.5, 3.0, 4.5, 6.0, 7.5])
    assert sorted(gtsam.Symbol(k).index() for k in backend.window_keys) == [4, 5]


def test_a_bound_on_keyframes_below_the_rest_confirmation_is_refused():
    with pytest.raises(ConfigError, match=r"'fixed_lag.max_keyframes': must hold more than "
                                          r"zupt.confirm_s \(0.5 s\)"):
        Config({"fixed_lag.max_keyframes": 5, "keyframe.min_interval_s": 0.1})
    Config({"fixed_lag.max_keyframes": 6, "keyframe.min_interval_s": 0.1})


def _watched_run(cfg):
    """A 30 s synthetic run (stereo tracks with two cameras), recording which (track,
    (keyframe, camera)) observations went into the prior (seen just before the estimator
    restarts folded tracks or forgets the folded projection factors of landmark tracks)
    and which observations the live factors of the window hold after each keyframe."""
    stereo = StereoParams() if cfg["cameras.count"] > 1 else None
    recording = synthetic_recording(cfg, TrackParams(), seed=3, duration_s=30.0,
                                    stereo=stereo)
    estimator = Estimator(cfg)
    seen_in_prior: set[tuple[int, tuple[int, int]]] = set()
    violations: list[tuple[int, tuple[int, int]]] = []
    restart = estimator.vision.restart_folded

    def watching_restart(backend, touched):
        folded = backend.folded_slots
        for track in [*estimator.vision.tracks.tracks.values(), *estimator.vision.ended,
                      *touched]:
            if track.landmark is not None:
                seen_in_prior.update((track.track_id, view)
                                     for view, slot in track.obs_slots.items() if slot in folded)
            elif track.in_graph and track.slot in folded:
                seen_in_prior.update((track.track_id, view) for view in track.views())
        restart(backend, touched)

    estimator.vision.restart_folded = watching_restart
    outputs = []
    for event in feed.events(recording):
        new = estimator.add_imu(event) if hasattr(event, "acc") else estimator.add_features(event)
        outputs += new
        if new:
            for track in estimator.vision.tracks.in_graph():
                live = track.obs_slots if track.landmark is not None else track.views()
                violations += [(track.track_id, view) for view in live
                               if (track.track_id, view) in seen_in_prior]
    return recording, estimator, outputs, seen_in_prior, violations


@pytest.fixture(scope="module")
def fixed_lag_run():
    return _watched_run(FL)


def test_no_observation_is_counted_twice_with_landmarks(fixed_lag_run):
    """Tracks reaching the window's edge become landmarks: each observation has one
    projection factor, folded into the prior at most once, never added again."""
    _, estimator, _, seen_in_prior, violations = fixed_lag_run
    assert estimator.stats.tracks_to_landmarks > 50
    assert len(seen_in_prior) > 500
    assert violations == []


def test_no_observation_is_counted_twice_with_stereo():
    """The same with rig factors: each (keyframe, camera) observation goes into the prior
    at most once, cam1's included."""
    _, estimator, _, seen_in_prior, violations = _watched_run(
        Config({"backend": "fixed_lag", "cameras.count": 2}))
    assert estimator.stats.tracks_to_landmarks > 50
    assert sum(1 for _, (_, cam) in seen_in_prior if cam == 1) > 500
    assert violations == []


def test_the_prior_holds_no_young_pose(monkeypatch):
    """With the landmark edge policy no smart factor is folded into the prior (tracks that
    ended become landmarks too; one that cannot loses its leaving observations), so the
    only pose in the prior is the one after the keyframe that left: FEJ never holds a
    pose at an estimate only a few keyframes old."""
    cfg = Config({"backend": "fixed_lag", "fixed_lag.fej_states": "all"})
    recording = synthetic_recording(cfg, TrackParams(), seed=2, duration_s=20.0)
    update = FixedLagBackend.update
    held = []

    def spy(self, *args, **kwargs):
        slots = update(self, *args, **kwargs)
        poses = {gtsam.Symbol(key).index() for f in self.prior_factors().values()
                 for key in f.keys() if gtsam.Symbol(key).chr() == ord("x")}
        frozen = {gtsam.Symbol(key).index() for key in self._fixed
                  if gtsam.Symbol(key).chr() == ord("x")}
        window = [gtsam.Symbol(key).index() for key in self.window_keys
                  if gtsam.Symbol(key).chr() == ord("x")]
        held.append((poses, frozen, min(window)))
        return slots

    monkeypatch.setattr(FixedLagBackend, "update", spy)
    estimator = Estimator(cfg)
    feed.run(estimator, recording)
    marginalized = [(poses, frozen, oldest) for poses, frozen, oldest in held if poses]
    assert len(marginalized) > 50
    assert estimator.stats.tracks_to_landmarks > 50
    for poses, frozen, oldest in marginalized:
        assert poses == {oldest} and frozen == {oldest}


def test_no_observation_is_counted_twice_with_restarts():
    """Once a track's smart factor is folded into the prior, no later factor holds any of
    the observations it held (the track restarts with new observations only)."""
    _, estimator, _, seen_in_prior, violations = _watched_run(
        FL.with_values({"fixed_lag.edge_policy": "restart", "fixed_lag.lag_s": 2.0}))
    assert estimator.stats.tracks_restarted > 50
    assert len(seen_in_prior) > 1000
    assert violations == []


def test_yaw_variance_never_drops_below_start_and_position_variance_grows(fixed_lag_run):
    recording, _, outputs, _, _ = fixed_lag_run
    ros = [pose_cov_gtsam_to_ros(o.estimate.pose_cov, o.estimate.R_WB) for o in outputs]
    yaw = np.array([c[5, 5] for c in ros])
    position = np.array([np.trace(c[:3, :3]) for c in ros])
    assert yaw.min() >= yaw[0] * (1 - 1e-6)
    assert yaw[-1] > 10 * yaw[0]
    path = np.cumsum(np.r_[0, np.linalg.norm(np.diff([o.estimate.p_WB for o in outputs], axis=0), axis=1)])
    # position variance grows with the distance travelled (a monotone trend, not noise)
    assert np.corrcoef(path, position)[0, 1] > 0.8
    assert position[-1] > 20 * position[0]


def test_fixed_lag_is_consistent_on_short_runs(fixed_lag_run):
    recording, _, outputs, _, _ = fixed_lag_run
    published = [PublishedPose(o.estimate.t_ns, o.estimate.R_WB, o.estimate.p_WB,
                               pose_cov_gtsam_to_ros(o.estimate.pose_cov, o.estimate.R_WB))
                 for o in outputs]
    result = pose_nees(published, recording.groundtruth).summary()
    # a single run: a wide band (the 10-seed band is in benchmarks/consistency.py)
    assert 1.5 < result["pose_nees_mean"] < 18.0
    assert 0.5 < result["orientation_nees_mean"] < 9.0


def test_fixed_lag_accuracy_is_within_25_percent_of_isam2(fixed_lag_run):
    recording, estimator, outputs, _, _ = fixed_lag_run
    assert estimator.stats.solver_failures == 0
    fixed = ate(trajectory_of(outputs), recording.groundtruth).rmse_m
    full = ate(trajectory_of(feed.run(Estimator(Config()), recording)),
               recording.groundtruth).rmse_m
    assert fixed <= 1.25 * full
    assert fixed < 0.05


def _yaw_sd_ratio(overrides, duration=20.0, seed=3):
    """min / start of the published yaw σ on a run whose gauge prior leaves yaw at
    0.05 rad: no measurement observes yaw, so any decrease is spurious information."""
    cfg = Config({"init.yaw_position_sigma": 0.05, **overrides})
    recording = synthetic_recording(cfg, TrackParams(), seed=seed, duration_s=duration)
    estimator = Estimator(cfg)
    outputs = feed.run(estimator, recording)
    assert estimator.stats.solver_failures == 0
    yaw = np.sqrt([pose_cov_gtsam_to_ros(o.estimate.pose_cov, o.estimate.R_WB)[5, 5]
                   for o in outputs])
    return yaw.min() / yaw[0]


def test_relinearizing_the_prior_creates_yaw_information_fej_does_not():
    """The gauge test on the default settings: FEJ holds every state the prior touches,
    and the yaw σ never shrinks, on several seeds. Relinearizing the poses (fej_states
    landmarks) or the prior itself (the ablation) makes yaw look observed."""
    defaults = [_yaw_sd_ratio({"backend": "fixed_lag"}, seed=s) for s in (1, 2, 3)]
    poses_free = _yaw_sd_ratio({"backend": "fixed_lag", "fixed_lag.fej_states": "landmarks"})
    ablation = _yaw_sd_ratio({"backend": "fixed_lag", "fixed_lag.fej": False})
    full = _yaw_sd_ratio({"backend": "isam2"})
    restart = _yaw_sd_ratio({"backend": "fixed_lag", "fixed_lag.edge_policy": "restart"})
    assert full > 0.99  # full smoothing relinearizes everything at one point: consistent
    assert min(defaults) > 0.99
    assert ablation < 0.2  # the relinearized prior: yaw looks observed
    # relinearized poses next to frozen landmarks leak (0.27-0.52 over seeds 1-4)
    assert poses_free < 0.7 and poses_free > 2 * ablation
    assert restart > 0.8


def test_growing_smart_factors_in_place_solves_exactly_as_rebuilding_them(monkeypatch):
    """The window relinearizes every factor at every solve, so a factor grown in place
    (with the key index told) must give the very solution of rebuilding it."""
    cfg = Config({"backend": "fixed_lag"})
    recording = synthetic_recording(cfg, TrackParams(), seed=5, duration_s=12.0)
    in_place = []
    update = FixedLagBackend.update

    def spy(self, factors, values, timestamps, remove, affected=None):
        in_place.append(len(affected or {}))
        return update(self, factors, values, timestamps, remove, affected)

    monkeypatch.setattr(FixedLagBackend, "update", spy)
    grown = feed.run(Estimator(cfg), recording)
    assert sum(in_place) > 1000  # most tracks grew in place
    monkeypatch.setattr(FixedLagBackend, "grows_factors_in_place", False)
    rebuilt = feed.run(Estimator(cfg), recording)
    assert len(grown) == len(rebuilt) > 50
    for a, b in zip(grown, rebuilt):
        assert a.estimate.t_ns == b.estimate.t_ns
        assert np.allclose(a.estimate.p_WB, b.estimate.p_WB, atol=1e-7)
        assert np.allclose(a.estimate.pose_cov, b.estimate.pose_cov, rtol=1e-5, atol=1e-12)
    assert grown[-1].tracks_in_graph > 20


def _world_yaw_direction(x0: gtsam.Values, keys: list[int]) -> np.ndarray:
    """The tangent at ``x0`` of turning the whole world about gravity (z, through the
    origin): ω = Rᵀ e_z and ρ = Rᵀ (e_z × p) for a pose ([ω; ρ], GTSAM's order),
    e_z × v for a velocity, e_z × l for a landmark, nothing for a bias."""
    e_z = np.array([0.0, 0.0, 1.0])
    blocks = []
    for key in keys:
        kind = chr(gtsam.Symbol(key).chr())
        if kind == "x":
            pose = x0.atPose3(key)
            R = pose.rotation().matrix()
            blocks.append(np.r_[R.T @ e_z, R.T @ np.cross(e_z, pose.translation())])
        elif kind == "v":
            blocks.append(np.cross(e_z, x0.atVector(key)))
        elif kind == "l":
            blocks.append(np.cross(e_z, x0.atPoint3(key)))
        else:
            blocks.append(np.zeros(6))
    return np.concatenate(blocks)


@pytest.mark.parametrize("states, leaks", [("all", False), ("landmarks", True)])
def test_the_prior_holds_no_yaw_information_of_its_own(states, leaks):
    """No measurement observes yaw, so the marginalization prior's information along a
    turn of the whole world about gravity can only be what the initial yaw prior put
    there, 1/σ², however many keyframes it has absorbed, when every state it touches is
    held at its first estimate: never more, to numerical precision. (A little less is
    right: marginalizing through finite measurement information dilutes the initial
    prior, 0.13 % after 68 marginalizations here.) Relinearized poses make it grow."""
    sigma = 0.05
    cfg = Config({"backend": "fixed_lag", "fixed_lag.fej_states": states,
                  "init.yaw_position_sigma": sigma})
    recording = synthetic_recording(cfg, TrackParams(), seed=1, duration_s=12.0)
    estimator = Estimator(cfg)
    feed.run(estimator, recording)
    backend = estimator._backend
    assert backend.marginalizations > 40
    (slot, prior), = backend.prior_factors().items()
    keys = list(prior.keys())
    A = prior.factor().jacobian()[0]
    d = _world_yaw_direction(backend.prior_points[slot], keys)
    ratio = float(d @ A.T @ A @ d) * sigma**2
    print(f"fej_states {states}: prior yaw information / initial {ratio:.5f}")
    if leaks:
        assert ratio > 1.5
    else:
        assert 0.99 < ratio < 1.0 + 1e-6


def _links_across_blackout(seed: int, monkeypatch) -> list[int]:
    """The tracks whose observation after a 1.2 s camera blackout (a 1 s lag) went to a
    landmark that was there before, their previous observation from before the
    blackout. In the first image after it every other track is 40 px off: refused by
    the gate, but still reported, so those are seen again a keyframe later, once every
    keyframe that saw them before has left."""
    cfg = Config({"backend": "fixed_lag", "fixed_lag.lag_s": 1.0})
    recording = synthetic_recording(cfg, TrackParams(), seed=seed, duration_s=20.0)
    t0 = recording.imu_t_ns[0]
    begin, end = t0 + 10_000_000_000, t0 + 11_200_000_000
    frames = [f for f in recording.frames if not begin <= f.t_ns < end]
    first = next(i for i, f in enumerate(frames) if f.t_ns >= end)
    xy = frames[first].xy.copy()
    xy[frames[first].ids % 2 == 0] += 40.0 / cfg.K[0, 0]
    frames[first] = dataclasses.replace(frames[first], xy=xy)
    recording = dataclasses.replace(recording, frames=frames)
    changes = TrackFactors.changes
    stamps: dict[int, int] = {}
    links = []

    def spy(self, backend, k, t_ns, *args, **kwargs):
        stamps[k] = t_ns
        held = {t.track_id for t in self.tracks.tracks.values() if t.landmark is not None}
        out = changes(self, backend, k, t_ns, *args, **kwargs)
        links.extend(track.track_id for track, views in out.added
                     if track.track_id in held and views == ((k, 0),) and t_ns >= end
                     and stamps.get(track.keyframes[-2], 0) < begin)
        return out

    monkeypatch.setattr(TrackFactors, "changes", spy)
    estimator = Estimator(cfg)
    outputs = feed.run(estimator, recording)
    assert estimator.stats.resets == 0 and any(o.estimate.t_ns >= end for o in outputs)
    return sorted(set(links))


def test_a_landmark_links_observations_across_a_camera_blackout(monkeypatch):
    """A blackout longer than the window marginalizes every keyframe that saw a point; a
    track that is still alive becomes a landmark that stays a lag long, so the point's
    next observation links to the old ones, also when the first image after the blackout
    had it refused (an ended track's landmark leaves with its newest keyframe instead;
    with it, none of these tracks links)."""
    refused = []
    for seed in (2, 3, 4):
        links = _links_across_blackout(seed, monkeypatch)
        monkeypatch.undo()
        print(f"seed {seed}: tracks linked across the blackout {links}")
        refused += [tid for tid in links if tid % 2 == 0]
    assert len(refused) >= 2
