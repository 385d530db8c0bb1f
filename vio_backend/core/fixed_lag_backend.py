"""Fixed-lag sliding window with an explicit marginalization prior kept at its first
linearization point (FEJ).

The window holds the newest keyframes (by the time seen, ``fixed_lag.lag_s``, or by
count, ``fixed_lag.lag_keyframes``). When a keyframe leaves, every factor touching its
states is linearized at the current estimate, the leaving variables are eliminated (the Schur
complement Λ_rr − Λ_rm Λ_mm⁻¹ Λ_mr of the linearized system), and what remains on the
connected ("separator") variables becomes a ``LinearContainerFactor``:

    r(x) = r_p + J_p (x ⊟ x0),   J_p and x0 frozen at the moment of marginalization.

That is the first-estimates prior (``fixed_lag.fej: true``). Its Jacobian never moves, so
the directions the marginalized measurements could not observe (global position and yaw)
stay without information, however the estimate moves later. Explicit landmarks that
enter the prior also keep their first estimate as linearization point in every factor
(their estimate moves as x0 ⊕ δ): relinearizing a point that a frozen prior ties to
marginalized poses rotates it out of the prior's nullspace and makes yaw look observed.
The poses and velocities the prior touches are held too (``fixed_lag.fej_states: all``, the
default): every variable then has one linearization point in every factor, so the
system keeps the nullspace of the unobservable directions and no yaw information comes
from nowhere. ``fej_states: landmarks`` relinearizes them, which leaks yaw information
(the gauge benchmark). No smart factor is ever folded into the prior (the estimator turns
them into landmarks first), so the only pose held is the one after the keyframe that
left, at an estimate already a lag old, and only until it leaves itself. Moving the held
points along with the window's drift (a common translation) is not needed then, and it
cost accuracy: moving a landmark's linearization point changes its Jacobians in every
projection factor (bundled bag 0.048 m without, 0.058 m with).

The ablation (``fixed_lag.fej: false``) relinearizes the prior: before every solve the
nonlinear factors folded by the last ``fixed_lag.ablation_depth`` marginalizations are
linearized again, the marginalized states at the estimates they left with and the window
states at their current estimate, and re-eliminated. The prior's Jacobian then follows
the estimate while the states it was built from do not, so the linearized system no
longer has the nullspace of the unobservable directions: the spurious information FEJ
exists to prevent (measured by the gauge test and the NEES benchmark).

The solver is a small Gauss-Newton / Levenberg-Marquardt loop over the window, written
here so that the estimator learns which factors were folded into the prior
(``folded_slots``) and can stop feeding those tracks.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import gtsam
import numpy as np

from .config import Config
from .isam2_backend import solver_errors
from .keyframes import BLIND_INTERVAL_NS
from .keys import symbol_chr

# Damping [information units]: a pose seen by a hundred tracks at 1 px has information
# of order 1e7 per radian², so smaller values would repeat the Gauss-Newton step.
LAMBDA_INITIAL = 1e2
LAMBDA_FACTOR = 10.0
LAMBDA_MAX = 1e7
# The pull [information units] on every variable when the window's system is not
# positive definite: against the 1e4-1e7 a solved pose, velocity or bias has, it only
# decides the directions nothing else does (a point's depth: σ 0.1 m).
REGULARIZATION = 1e2
STATE_CHARS = ("x", "v", "b")


@dataclass
class Marginalization:
    """One marginalization, as the relinearizing ablation needs it: the keys that left,
    their estimates then, the nonlinear factors folded, the priors folded with them
    (``inputs``) and the prior factors it produced (``outputs``)."""

    keys: list[int]
    marginal_values: gtsam.Values
    nonlinear: list[gtsam.NonlinearFactor]
    inputs: list[gtsam.LinearContainerFactor]
    outputs: list[gtsam.LinearContainerFactor]


def schur_prior(factors: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                keys: list[int], pull: float = 0.0
                ) -> tuple[list[gtsam.GaussianFactor], list[int]]:
    """Linearize ``factors`` at ``values`` and eliminate ``keys``: the Gaussian factors left
    on the other variables, and those variables (the separator). ``pull`` > 0 adds
    pull·|δ|² on ``keys`` first (see ``FixedLagBackend._marginalize``)."""
    linear = factors.linearize(values)
    if pull > 0.0:
        linear = _damped(linear, _subset(values, keys), pull, {})
    ordering = gtsam.Ordering()
    for key in keys:
        ordering.push_back(key)
    _, remaining = linear.eliminatePartialSequential(ordering)
    kept = [remaining.at(i) for i in range(remaining.size())
            if remaining.at(i) is not None and not remaining.at(i).empty()]
    separator = sorted({key for factor in kept for key in factor.keys()})
    return kept, separator


class FixedLagBackend:
    """The backend interface of ``Isam2Backend``: update / estimate / joint_covariance."""

    name = "fixed_lag"
    grows_factors_in_place = True  # every solve linearizes every factor afresh

    def __init__(self, cfg: Config) -> None:
        self.lag_s = cfg["fixed_lag.lag_s"]
        self.lag_keyframes = cfg["fixed_lag.lag_keyframes"]
        self.max_keyframes = cfg["fixed_lag.max_keyframes"]
        # an interval longer than this [s] is a camera gap, not counted towards the lag
        self.blind_s = max(BLIND_INTERVAL_NS / 1e9, 2.0 * cfg["keyframe.max_interval_s"])
        self.fej = cfg["fixed_lag.fej"]
        self.fej_all = self.fej and cfg["fixed_lag.fej_states"] == "all"
        self.max_iterations = cfg["fixed_lag.max_iterations"]
        self.relative_tol = cfg["fixed_lag.relative_error_tol"]
        self._factors: dict[int, gtsam.NonlinearFactor] = {}
        self._key_slots: dict[int, set[int]] = {}
        self._theta = gtsam.Values()  # linearization point
        self._fixed: set[int] = set()  # FEJ states: linearization point held at x0
        self._delta: dict[int, np.ndarray] = {}  # their estimate is x0 ⊕ delta
        self._estimate = gtsam.Values()
        self._timestamps: dict[int, float] = {}
        self._next_slot = 0
        self._linear: gtsam.GaussianFactorGraph | None = None
        self._tree: gtsam.GaussianBayesTree | None = None  # its elimination
        self._step: gtsam.VectorValues | None = None  # and its solution
        self._newest: list[int] = []  # the newest keyframe's keys: eliminated last
        self._history: deque[Marginalization] = deque(maxlen=cfg["fixed_lag.ablation_depth"])
        self.folded_slots: set[int] = set()  # factors folded into the prior by the last update
        self.prior_points: dict[int, gtsam.Values] = {}  # linearization point x0 of each prior
        self.marginalizations = 0
        self.regularized = 0  # eliminations that needed REGULARIZATION

    # ------------------------------------------------------------------ interface
    def update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values,
               timestamps: dict[int, float], remove: list[int],
               affected: dict[int, list[int]] | None = None) -> list[int]:
        """Add factors and values, remove factors by slot, solve, then marginalize the
        keyframes older than the lag. Returns the new factors' slots. ``affected``: slot ->
        keys newly added to a factor already in the window (grown in place); every solve
        linearizes every factor afresh, so only the key index needs them."""
        with solver_errors():
            for slot in remove:
                self._remove(slot)
            for slot, keys in (affected or {}).items():
                for key in keys:
                    self._key_slots.setdefault(key, set()).add(slot)
            slots = [self._insert(factors.at(i)) for i in range(factors.size())]
            self._theta.insert(values)
            self._timestamps.update(timestamps)
            if timestamps:
                newest = max(timestamps.values())
                self._newest = [key for key, t in timestamps.items()
                                if t == newest and symbol_chr(key) in STATE_CHARS]
            if not self.fej:
                self._relinearize_prior()
            start = gtsam.Values(self._estimate)  # the evaluation point before the new values
            start.insert(values)
            estimate = self._optimize(start)
            self.folded_slots = set()
            for key in self._marginalize_old():
                estimate.erase(key)
            self._estimate = estimate
        return slots

    def refine(self, iterations: int) -> None:
        """Up to ``iterations`` more Levenberg-Marquardt steps on the window as it is."""
        with solver_errors():
            self._estimate = self._optimize(self._estimate, iterations)

    @property
    def estimate(self) -> gtsam.Values:
        return self._estimate

    def joint_covariance(self, keys: list[int]) -> np.ndarray:
        """Joint marginal of ``keys`` from the last linear system of the solve (the newest
        states' marginal is the same before and after marginalizing the oldest).

        The solve eliminates the newest keyframe's states last, so they sit in the root
        clique of its Bayes tree; a root's conditional is its frontals' marginal, so the
        covariance of those is one small inverse: (RᵀR)⁻¹, the blocks of ``keys`` taken
        from it. Other keys fall back to GTSAM's general marginals."""
        with solver_errors("marginal covariance failed: "):
            root = (_root_covariance(self._tree, self._step, keys)
                    if self._tree is not None else None)
            if root is not None:
                return root
            linear = self._linear if self._linear is not None else self._graph().linearize(
                self._theta)
            marginals = gtsam.Marginals(linear, self._theta.zeroVectors())
            key_vector = gtsam.KeyVector()
            for key in keys:
                key_vector.append(key)
            joint = marginals.jointMarginalCovariance(key_vector)
        return np.block([[joint.at(a, b) for b in keys] for a in keys])

    def num_factors(self) -> int:
        return len(self._factors)

    @property
    def num_states(self) -> int:
        """Keyframe poses in the window."""
        return sum(1 for key in self._timestamps if symbol_chr(key) == "x")

    @property
    def window_keys(self) -> list[int]:
        return list(self._timestamps)

    def timestamp(self, key: int) -> float:
        """The stamp [s] of a key in the window."""
        return self._timestamps[key]

    def prior_factors(self) -> dict[int, gtsam.LinearContainerFactor]:
        """The marginalization prior(s) in the window, by slot."""
        return {slot: f for slot, f in self._factors.items()
                if isinstance(f, gtsam.LinearContainerFactor)}

    # ------------------------------------------------------------------ bookkeeping
    def _insert(self, factor: gtsam.NonlinearFactor) -> int:
        slot = self._next_slot
        self._next_slot += 1
        self._factors[slot] = factor
        for key in factor.keys():
            self._key_slots.setdefault(key, set()).add(slot)
        return slot

    def _remove(self, slot: int) -> gtsam.NonlinearFactor:
        self.prior_points.pop(slot, None)
        factor = self._factors.pop(slot, None)
        if factor is None:
            raise ValueError(f"factor slot {slot} is not in the window")
        for key in factor.keys():
            self._key_slots[key].discard(slot)
        return factor

    def _graph(self) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph()
        for factor in self._factors.values():
            graph.add(factor)
        return graph

    # ------------------------------------------------------------------ solving
    def _evaluation_point(self) -> gtsam.Values:
        """theta, with the FEJ landmarks moved by their offsets."""
        if not self._delta:
            return gtsam.Values(self._theta)
        held = gtsam.VectorValues()
        for key, d in self._delta.items():
            held.insert(key, d)
        return _retract_some(self._theta, held)

    def _optimize(self, point: gtsam.Values, iterations: int | None = None) -> gtsam.Values:
        """Gauss-Newton over the window, damped (Levenberg-Marquardt) only when a step
        would increase the error by more than the convergence tolerance: near the
        minimum a Gauss-Newton step can raise the error by rounding, and damping that
        only costs solves. The last elimination is kept for the covariance. ``point`` is
        the evaluation point it starts from (theta with the FEJ offsets); returns the one
        it ends at (an accepted step's candidate is the next one, offsets included)."""
        graph = self._graph()
        error = graph.error(point)
        for _ in range(iterations or self.max_iterations):
            linear = graph.linearize(self._theta)
            self._linear = linear
            self._tree = self._eliminate(linear)
            step = self._step = self._tree.optimize()
            candidate = self._theta.retract(step)
            new_error = graph.error(candidate)
            tolerance = self.relative_tol * max(error, 1e-12)
            lam = LAMBDA_INITIAL
            while new_error > error + tolerance and lam <= LAMBDA_MAX:
                step = _solve(linear, self._theta, lam, self._delta)
                candidate = self._theta.retract(step)
                new_error = graph.error(candidate)
                lam *= LAMBDA_FACTOR
            if new_error > error:
                return point  # no step decreases the error: keep the current solution
            self._accept(candidate, step)
            point = candidate
            converged = error - new_error <= tolerance
            error = new_error
            if converged:
                return point
        return point

    def _eliminate(self, linear: gtsam.GaussianFactorGraph) -> gtsam.GaussianBayesTree:
        """The window's elimination, the newest keyframe's states last. A system that is
        not positive definite (a landmark seen along nearly one ray that lost its depth
        with an observation the gate took, or rounding in the dense prior) is eliminated
        again with a weak pull of every variable towards where it is (``REGULARIZATION``,
        counted in ``regularized``): a restart of the graph would lose far more."""
        newest = [key for key in self._newest if self._theta.exists(key)]
        try:
            return linear.eliminateMultifrontal(
                gtsam.Ordering.ColamdConstrainedLastGaussianFactorGraph(linear, newest))
        except RuntimeError as exc:
            if not _indeterminate(exc):
                raise
        self.regularized += 1
        damped = _damped(linear, self._theta, REGULARIZATION, self._delta)
        return damped.eliminateMultifrontal(
            gtsam.Ordering.ColamdConstrainedLastGaussianFactorGraph(damped, newest))

    def _accept(self, candidate: gtsam.Values, step: gtsam.VectorValues) -> None:
        """Move the linearization point to ``candidate``, except for the FEJ landmarks,
        which keep x0 and carry the step (taken from x0) as their offset."""
        if not self._fixed:
            self._theta = gtsam.Values(candidate)
            return
        for key in self._fixed:
            self._delta[key] = np.asarray(step.at(key))
        held = _subset(self._theta, sorted(self._fixed))
        self._theta = gtsam.Values(candidate)
        self._theta.update(held)

    # ------------------------------------------------------------------ marginalization
    def _cutoff(self, t_new: float | None = None) -> float:
        """Stamps before this leave the window (``t_new``: as if a state at it existed).

        The lag counts the time seen, not the clock: an interval between two keyframes
        longer than ``blind_s`` (images missing) does not count towards it. After
        a camera blackout longer than the lag the keyframe before it would otherwise leave
        with the first one after it, and the blackout's long IMU factor would be frozen
        into the prior at the IMU's prediction, before any new track has placed the
        keyframe; the new tracks then set the scale from that."""
        stamps = sorted(set(self._timestamps.values()) | ({t_new} if t_new is not None else set()))
        if not stamps:
            return -np.inf
        if self.lag_keyframes > 0:
            return stamps[-self.lag_keyframes] if len(stamps) > self.lag_keyframes else -np.inf
        blind = 0.0  # of the intervals after each stamp, walking back from the newest
        cutoff = stamps[0]
        for later, earlier in zip(stamps[:0:-1], stamps[-2::-1]):
            if later - earlier > self.blind_s:
                blind += later - earlier
            if earlier + blind < stamps[-1] - self.lag_s:
                cutoff = later
                break
        if 0 < self.max_keyframes < len(stamps):
            return max(cutoff, stamps[-self.max_keyframes])
        return cutoff

    def leaving_keys(self, t_new: float) -> list[int]:
        """Keys the next update, whose newest stamp is ``t_new``, will marginalize."""
        cutoff = self._cutoff(t_new)
        return [key for key, t in self._timestamps.items() if t < cutoff]

    def _marginalize_old(self) -> list[int]:
        """Marginalize the keys older than the lag; returns them."""
        cutoff = self._cutoff()
        leaving = sorted(k for k, t in self._timestamps.items() if t < cutoff)
        if leaving:
            self._marginalize(leaving)
        return leaving

    def _marginalize(self, keys: list[int]) -> None:
        """Replace every factor touching ``keys`` by the Schur complement on the rest."""
        slots = sorted(set().union(*(self._key_slots.get(k, set()) for k in keys)))
        folded = [self._factors[slot] for slot in slots]
        sources = gtsam.NonlinearFactorGraph()
        for factor in folded:
            sources.add(factor)
        try:
            gaussians, separator = schur_prior(sources, self._theta, keys)
        except RuntimeError as exc:
            # a leaving landmark without depth: the pull keeps its depth where it is and
            # passes on a little less than all of what the rest of it tells the window
            if not _indeterminate(exc):
                raise
            self.regularized += 1
            gaussians, separator = schur_prior(sources, self._theta, keys, REGULARIZATION)
        # the ablation's history rebuilds priors from the leaving states' last estimate
        marginal_values = None if self.fej else _subset(self._evaluation_point(), keys)
        for slot in slots:
            self._remove(slot)
        for key in keys:
            self._theta.erase(key)
            self._timestamps.pop(key, None)
            self._key_slots.pop(key, None)
            self._fixed.discard(key)
            self._delta.pop(key, None)
        if self.fej:
            # biases are not among the unobservable directions: they always relinearize
            frozen = ("l", "x", "v") if self.fej_all else ("l",)
            self._fixed.update(k for k in separator if symbol_chr(k) in frozen)
        point = _subset(self._theta, separator)
        outputs = [gtsam.LinearContainerFactor(g, point) for g in gaussians]
        for factor in outputs:
            self.prior_points[self._insert(factor)] = point
        self.folded_slots.update(slots)
        self.marginalizations += 1
        if not self.fej:
            priors = [f for f in folded if isinstance(f, gtsam.LinearContainerFactor)]
            self._history.append(Marginalization(
                keys, marginal_values,
                [f for f in folded if not isinstance(f, gtsam.LinearContainerFactor)],
                priors, outputs))

    def _relinearize_prior(self) -> None:
        """Ablation: rebuild the prior of the last marginalizations at the current estimate
        (see the module docstring). Priors older than the history stay as they were."""
        if not self._history:
            return
        chain = list(self._history)
        rebuilt = {id(f) for m in chain for f in m.outputs}
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for m in chain:
            for factor in m.nonlinear + [f for f in m.inputs if id(f) not in rebuilt]:
                graph.add(factor)
            values.insert(m.marginal_values)
        window = {key for i in range(graph.size()) for key in graph.at(i).keys()}
        window -= {key for m in chain for key in m.keys}
        missing = [key for key in window if not self._theta.exists(key)]
        if missing:  # a state that left outside this chain: cannot rebuild, keep as is
            return
        values.insert(_subset(self._theta, sorted(window)))
        gaussians, separator = schur_prior(graph, values, [k for m in chain for k in m.keys])
        stale = [slot for slot, f in self._factors.items() if id(f) in rebuilt]
        for slot in stale:
            self._remove(slot)
        point = _subset(self._theta, separator)
        chain[-1].outputs = [gtsam.LinearContainerFactor(g, point) for g in gaussians]
        for factor in chain[-1].outputs:
            self.prior_points[self._insert(factor)] = point


def _solve(linear: gtsam.GaussianFactorGraph, theta: gtsam.Values, lam: float,
           targets: dict[int, np.ndarray]) -> gtsam.VectorValues:
    """The step from theta minimizing the linearized error, plus λ|δ − δ_now|² when λ > 0
    (δ_now: the offsets of the FEJ landmarks, zero elsewhere)."""
    if lam == 0.0:
        return linear.optimize()
    return _damped(linear, theta, lam, targets).optimize()


def _indeterminate(exc: RuntimeError) -> bool:
    """GTSAM's bare RuntimeError for a system Cholesky cannot factor (not positive definite)."""
    return "Indeterminate linear system" in str(exc)


def _damped(linear: gtsam.GaussianFactorGraph, theta: gtsam.Values, lam: float,
            targets: dict[int, np.ndarray]) -> gtsam.GaussianFactorGraph:
    """``linear`` with λ|δ − δ_now|² on every variable of ``theta`` (see ``_solve``)."""
    damped = gtsam.GaussianFactorGraph()
    damped.push_back(linear)
    zero = theta.zeroVectors()
    for key in theta.keys():
        dim = zero.at(key).shape[0]
        damped.push_back(gtsam.JacobianFactor(
            key, np.eye(dim), targets.get(key, np.zeros(dim)),
            gtsam.noiseModel.Isotropic.Sigma(dim, 1 / np.sqrt(lam))))
    return damped


def _root_covariance(tree: gtsam.GaussianBayesTree, step: gtsam.VectorValues,
                     keys: list[int]) -> np.ndarray | None:
    """The joint covariance of ``keys`` if they are all in one root clique of ``tree``
    (None otherwise), in the order given; ``step``, a solution of it, gives the dims.

    A root has no parents, so its conditional p(frontals) is their marginal with square
    root information R (upper triangular). The trailing frontals' marginal only needs the
    trailing block of R (R⁻¹ is upper triangular too, and its trailing block is that
    block's inverse), so the solve puts the keys asked for last and this inverts a block
    of their size, not the whole clique."""
    for root in tree.roots():
        conditional = root.conditional()
        frontals = list(conditional.keys())
        if not set(keys) <= set(frontals):
            continue
        dims = [step.at(key).shape[0] for key in frontals]
        offsets = np.concatenate([[0], np.cumsum(dims)]).astype(int)
        first = min(frontals.index(k) for k in keys)
        trailing = conditional.R()[offsets[first]:, offsets[first]:]
        inverse = np.linalg.inv(trailing)
        cov = inverse @ inverse.T
        index = np.concatenate([np.arange(offsets[frontals.index(k)] - offsets[first],
                                          offsets[frontals.index(k) + 1] - offsets[first])
                                for k in keys])
        return cov[np.ix_(index, index)]
    return None


def _retract_some(values: gtsam.Values, delta: gtsam.VectorValues) -> gtsam.Values:
    """``values`` with the keys of ``delta`` retracted by it."""
    moved = _subset(values, [k for k in values.keys() if delta.exists(k)])
    out = gtsam.Values(values)
    out.update(moved.retract(delta))
    return out


def _subset(values: gtsam.Values, keys: list[int]) -> gtsam.Values:
    """A copy of the entries of ``values`` for ``keys``."""
    wanted = set(keys)
    out = gtsam.Values(values)
    for key in list(out.keys()):
        if key not in wanted:
            out.erase(key)
    return out
