"""Fixed-lag sliding window with an explicit FEJ marginalization prior.

The window holds the newest keyframes (by time, ``fixed_lag.lag_s``, or by count,
``fixed_lag.lag_keyframes``). When a keyframe leaves, every factor touching its states is
linearized at the current linearization point, the leaving variables are eliminated
(the Schur complement of the linearized system), and what remains on the connected
("separator") variables becomes a ``LinearContainerFactor``:

    r(x) = r_p + J_p (x ⊟ x0),   J_p and x0 frozen at the moment of marginalization.

First-estimates Jacobians (FEJ, ``fixed_lag.fej``): the separator variables then keep x0
as their linearization point in *every* factor, not only in the prior, so all Jacobians
of a state are evaluated at one point and the linearized system keeps the nullspace of
the unobservable directions (global position and yaw). Their estimate still moves, as
x0 ⊕ δ. With FEJ off (the ablation) the other factors are relinearized at the current
estimate while the prior stays at x0, the classic source of spurious information.

The optimizer is a small Levenberg-Marquardt loop written here (rather than GTSAM's
fixed-lag smoothers) because it has to control per-variable linearization points, and
because the estimator must learn which factors were folded into the prior so it can
stop feeding those tracks (see ``folded_slots``).
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from .config import Config
from .isam2_backend import SolverError, first_sentence

LAMBDA_INITIAL = 1e-5
LAMBDA_FACTOR = 10.0
LAMBDA_MAX = 1e5


@dataclass
class MarginalizationRecord:
    """What one marginalization did (kept for diagnostics and tests)."""

    keys: list[int]
    separator: list[int]
    prior_slots: list[int]
    folded_slots: list[int]


class FixedLagBackend:
    """Backend interface of ``Isam2Backend``: update / estimate / joint_covariance."""

    name = "fixed_lag"

    def __init__(self, cfg: Config) -> None:
        self.lag_s = cfg["fixed_lag.lag_s"]
        self.lag_keyframes = cfg["fixed_lag.lag_keyframes"]
        self.fej = cfg["fixed_lag.fej"]
        self.max_iterations = cfg["fixed_lag.max_iterations"]
        self.relative_tol = cfg["fixed_lag.relative_error_tol"]
        self._factors: dict[int, gtsam.NonlinearFactor] = {}
        self._key_slots: dict[int, set[int]] = {}
        self._theta = gtsam.Values()  # linearization point
        self._delta: dict[int, np.ndarray] = {}  # offsets of FEJ-fixed keys from theta
        self._fixed: set[int] = set()
        self._timestamps: dict[int, float] = {}
        self._next_slot = 0
        self.folded_slots: set[int] = set()  # factors folded into the prior by the last update
        self.marginalizations: list[MarginalizationRecord] = []
        self._estimate = gtsam.Values()
        self._linear: gtsam.GaussianFactorGraph | None = None

    # ------------------------------------------------------------------ interface
    def update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values,
               timestamps: dict[int, float], remove: list[int]) -> list[int]:
        try:
            for slot in remove:
                self._remove(slot)
            slots = [self._insert(factors.at(i)) for i in range(factors.size())]
            self._theta.insert(values)
            self._timestamps.update(timestamps)
            self._optimize()
            self.folded_slots = set()
            self._marginalize_old()  # the newest state's marginal is the same before and after
            self._estimate = self._evaluation_point()
        except (RuntimeError, ValueError) as exc:
            raise SolverError(first_sentence(exc)) from exc
        return slots

    @property
    def estimate(self) -> gtsam.Values:
        return self._estimate

    def joint_covariance(self, keys: list[int]) -> np.ndarray:
        try:
            # the linear system of the last iteration: one linearization fewer per keyframe,
            # at a point at most one (converging) step away from the estimate
            linear = self._linear if self._linear is not None else self._linearize()
            marginals = gtsam.Marginals(linear, self._theta.zeroVectors())
            key_vector = gtsam.KeyVector()
            for key in keys:
                key_vector.append(key)
            joint = marginals.jointMarginalCovariance(key_vector)
            return np.block([[joint.at(a, b) for b in keys] for a in keys])
        except (RuntimeError, ValueError) as exc:
            raise SolverError(f"marginal covariance failed: {first_sentence(exc)}") from exc

    def num_factors(self) -> int:
        return len(self._factors)

    @property
    def window_keys(self) -> list[int]:
        return list(self._timestamps)

    def prior_factors(self) -> list[gtsam.LinearContainerFactor]:
        return [f for f in self._factors.values() if isinstance(f, gtsam.LinearContainerFactor)]

    # ------------------------------------------------------------------ graph bookkeeping
    def _insert(self, factor: gtsam.NonlinearFactor) -> int:
        slot = self._next_slot
        self._next_slot += 1
        self._factors[slot] = factor
        for key in factor.keys():
            self._key_slots.setdefault(key, set()).add(slot)
        return slot

    def _remove(self, slot: int) -> None:
        factor = self._factors.pop(slot, None)
        if factor is None:
            raise ValueError(f"factor slot {slot} is not in the window")
        for key in factor.keys():
            self._key_slots[key].discard(slot)

    def _graph(self) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph()
        for factor in self._factors.values():
            graph.add(factor)
        return graph

    def _evaluation_point(self) -> gtsam.Values:
        if not self._delta:
            return gtsam.Values(self._theta)
        zero = self._theta.zeroVectors()
        delta = gtsam.VectorValues()
        for key in self._theta.keys():
            delta.insert(key, self._delta.get(key, zero.at(key)))
        return self._theta.retract(delta)

    def _linearize(self) -> gtsam.GaussianFactorGraph:
        return self._graph().linearize(self._theta)

    # ------------------------------------------------------------------ optimization
    def _optimize(self) -> None:
        """Gauss-Newton on the window, damped (Levenberg-Marquardt) only when a step would
        increase the error, with FEJ keys held at their linearization point (their
        estimate moves through ``_delta``). The last linear system is kept: the marginal
        covariance is read from it."""
        graph = self._graph()
        error = graph.error(self._evaluation_point())
        for _ in range(self.max_iterations):
            linear = graph.linearize(self._theta)
            self._linear = linear
            lam = 0.0
            while True:
                step = self._solve_damped(linear, lam)
                candidate = self._theta.retract(step)
                new_error = graph.error(candidate)
                if new_error <= error:
                    break
                lam = LAMBDA_INITIAL if lam == 0.0 else lam * LAMBDA_FACTOR
                if lam > LAMBDA_MAX:
                    return  # no step decreases the error: keep the current solution
            self._accept(candidate, step)
            converged = error - new_error <= self.relative_tol * max(error, 1e-12)
            error = new_error
            if converged:
                return

    def _solve_damped(self, linear: gtsam.GaussianFactorGraph, lam: float) -> gtsam.VectorValues:
        """The step from theta minimizing the linearized error (+ λ|δ − δ_now|² if λ > 0)."""
        if lam == 0.0:
            return linear.optimize()
        damped = gtsam.GaussianFactorGraph()
        damped.push_back(linear)
        zero = self._theta.zeroVectors()
        sigma = gtsam.noiseModel.Isotropic.Sigma
        for key in self._theta.keys():
            dim = zero.at(key).shape[0]
            target = self._delta.get(key, np.zeros(dim))
            damped.push_back(gtsam.JacobianFactor(key, np.eye(dim), target,
                                                  sigma(dim, 1 / np.sqrt(lam))))
        return damped.optimize()

    def _accept(self, candidate: gtsam.Values, step: gtsam.VectorValues) -> None:
        """Move the linearization point to ``candidate``, except for FEJ-fixed keys, which
        keep theta = x0 and carry the step as their offset."""
        for key in self._fixed:
            self._delta[key] = np.asarray(step.at(key))
        self._theta = _merge(candidate, self._theta, self._fixed) if self._fixed else candidate

    # ------------------------------------------------------------------ marginalization
    def _cutoff(self) -> float:
        stamps = sorted(set(self._timestamps.values()))
        if not stamps:
            return -np.inf
        if self.lag_keyframes > 0:
            return stamps[-self.lag_keyframes] if len(stamps) > self.lag_keyframes else -np.inf
        return stamps[-1] - self.lag_s

    def _marginalize_old(self) -> None:
        cutoff = self._cutoff()
        leaving = [k for k, t in self._timestamps.items() if t < cutoff]
        if leaving:
            self._marginalize(leaving)

    def _marginalize(self, keys: list[int]) -> None:
        """Replace every factor touching ``keys`` by the Schur complement on the rest."""
        slots = sorted(set().union(*(self._key_slots.get(k, set()) for k in keys)))
        involved = gtsam.NonlinearFactorGraph()
        for slot in slots:
            involved.add(self._factors[slot])
        linear = involved.linearize(self._theta)
        ordering = gtsam.Ordering()
        for key in keys:
            ordering.push_back(key)
        _, remaining = linear.eliminatePartialSequential(ordering)
        separator = sorted({key for i in range(remaining.size())
                            for key in remaining.at(i).keys()})
        for slot in slots:
            self._remove(slot)
        for key in keys:
            self._theta.erase(key)
            self._delta.pop(key, None)
            self._fixed.discard(key)
            self._timestamps.pop(key, None)
            self._key_slots.pop(key, None)
        point = _subset(self._theta, separator)
        prior_slots = []
        for i in range(remaining.size()):
            factor = remaining.at(i)
            if factor is None or factor.empty():
                continue
            prior_slots.append(self._insert(gtsam.LinearContainerFactor(factor, point)))
        if self.fej:
            self._fixed.update(separator)
        self.folded_slots.update(slots)
        self.marginalizations.append(MarginalizationRecord(keys, separator, prior_slots, slots))


def _subset(values: gtsam.Values, keys: list[int]) -> gtsam.Values:
    """The entries of ``values`` for ``keys`` (a copy)."""
    out = gtsam.Values()
    out.insert(values)
    for key in list(out.keys()):
        if key not in keys:
            out.erase(key)
    return out


def _merge(candidate: gtsam.Values, theta: gtsam.Values, fixed: set[int]) -> gtsam.Values:
    """``candidate`` everywhere except the FEJ-fixed keys, which keep ``theta``."""
    merged = gtsam.Values()
    merged.insert(candidate)
    held = _subset(theta, list(fixed))
    merged.update(held)
    return merged
