"""iSAM2 incremental full smoothing behind the estimator's backend interface.

The estimator never mutates a factor that is already inside iSAM2 (that corrupts its
variable index, gtsam #1976): a grown smart factor is passed as a new factor and the old
one is removed by slot in the same update. Slots of the new factors are read back from
the update's result every time. With ``findUnusedFactorSlots`` iSAM2 reuses removed
slots in later updates, so the factor table does not grow by one entry per smart-factor
update.
"""
from __future__ import annotations

from collections import deque
from contextlib import contextmanager
from typing import Iterator

import gtsam
import numpy as np

from .config import Config
from .keys import symbol_chr


class SolverError(RuntimeError):
    """A solve failed (GTSAM raised). The estimator recovers from this; it carries why."""


def first_sentence(exc: BaseException) -> str:
    """GTSAM's messages start with a newline and run to a paragraph; keep the first lines
    up to the blank one, on one line (it names the offending key)."""
    lines = []
    for line in str(exc).strip().splitlines():
        if not line.strip():
            break
        lines.append(line.strip())
    return " ".join(lines) or type(exc).__name__


@contextmanager
def solver_errors(what: str = "") -> Iterator[None]:
    """GTSAM's failures (a bare RuntimeError; ValueError from the wrapper) as SolverError,
    carrying the first sentence of GTSAM's message after ``what``."""
    try:
        yield
    except (RuntimeError, ValueError) as exc:
        raise SolverError(what + first_sentence(exc)) from exc


def isam2_params(cfg: Config) -> gtsam.ISAM2Params:
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(cfg["isam2.relinearize_threshold"])
    params.relinearizeSkip = cfg["isam2.relinearize_skip"]
    params.findUnusedFactorSlots = cfg["isam2.find_unused_factor_slots"]
    params.setFactorization(cfg["isam2.factorization"])
    return params


class Isam2Backend:
    """Holds the whole graph; ``timestamps`` are accepted for interface parity and unused.

    ``estimate`` holds the variables of the newest updates only: what the estimator reads
    (the newest state, and the poses of the keyframes that live tracks saw, at most
    ``tracks.max_observations`` back). Computing the whole estimate after every update
    would cost time in proportion to the length of the run.
    """

    name = "isam2"
    grows_factors_in_place = False

    def __init__(self, cfg: Config) -> None:
        self._params = isam2_params(cfg)
        self.isam = gtsam.ISAM2(self._params)
        self._estimate = gtsam.Values()
        # keys of the newest updates, oldest first; a margin past the longest track
        self._recent: deque[list[int]] = deque(maxlen=2 * cfg["tracks.max_observations"] + 10)
        self.num_states = 0  # pose keys in the graph

    def update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values,
               timestamps: dict[int, float], remove: list[int],
               affected: dict[int, list[int]] | None = None) -> list[int]:
        """Add factors and values, remove factors by slot; returns the new factors' slots.

        ``affected`` (factors grown in place) must be empty: ``grows_factors_in_place`` is
        False. Told of a grown smart factor through ``newAffectedKeys``, iSAM2 kept solving
        with its cached linearization for a while (the bundled bag's ATE went from 0.050
        to 0.061 m), so grown factors are rebuilt and their old slots removed instead."""
        del timestamps
        if affected:
            raise ValueError("iSAM2 takes grown factors as new ones, not grown in place")
        update_params = gtsam.ISAM2UpdateParams()
        update_params.removeFactorIndices = list(remove)
        with solver_errors():
            result = self.isam.update(factors, values, update_params)
            new_keys = list(values.keys())
            self._recent.append(new_keys)
            self.num_states += sum(1 for key in new_keys if symbol_chr(key) == "x")
            self._estimate = self._recent_estimate()
        return list(result.getNewFactorsIndices())

    def _recent_estimate(self) -> gtsam.Values:
        return self.isam.calculateEstimate([key for keys in self._recent for key in keys])

    def refine(self, iterations: int) -> None:
        """More Gauss-Newton steps on the graph as it is: iSAM2 takes one per update,
        which a keyframe far from its prediction (after an IMU gap) needs several of."""
        with solver_errors():
            for _ in range(iterations):
                self.isam.update()
            self._estimate = self._recent_estimate()

    @property
    def estimate(self) -> gtsam.Values:
        return self._estimate

    def joint_covariance(self, keys: list[int]) -> np.ndarray:
        """Joint marginal covariance of ``keys``, blocks in the order given (one solve for
        all of them, cheaper than one marginal per key)."""
        key_vector = gtsam.KeyVector()
        for key in keys:
            key_vector.append(key)
        with solver_errors("marginal covariance failed: "):
            joint = self.isam.jointMarginalCovariance(key_vector)
        return np.block([[joint.at(a, b) for b in keys] for a in keys])

    def num_factors(self) -> int:
        return self.isam.getFactorsUnsafe().size()
