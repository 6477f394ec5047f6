"""CMA-ES (pycma 4.x) behind the :class:`~hilo_protocol.optimizer.base.Optimizer` seam.

Presets (``OptimizerSettings.preset``):

``"paper"``
    The paper's CMA-ES (Hansen's tutorial, Table I of the paper): weights
    ``∝ ln(μ+½) − ln i`` for ``i = 1..μ``, ``μ = ⌊λ/2⌋``, no negative weights (no active
    CMA), no mirrored sampling, tutorial c1, cμ, cc, cσ, dσ and hσ. pycma is steered
    onto these values through its options (see :func:`~._pycma.paper_options`); for
    n = 2, λ = 7 the effective values are μeff ≈ 2.029, c1 ≈ 0.1548, cμ ≈ 0.0579,
    cc ≈ 0.6246, cσ ≈ 0.4462, dσ ≈ 1.4462.
``"pycma"``
    pycma's own defaults, kept as they are, including active CMA (negative
    recombination weights) and, for λ < 6, mirrored sampling.

Bound handling — sample unbounded, apply the clipped point, update with the sample.
Each candidate is drawn from N(m, σ²C) exactly as in the paper's Algorithm 1 and the
tutorial; ``applied`` is ``sampled`` clipped coordinate-wise into [lower, upper] (so it
equals ``sampled`` whenever the sample is feasible), and pycma is told the *sampled*
point. Hence within the box the algorithm is literally the paper's, and the update
equations stay the tutorial's everywhere. pycma's ``BoundTransform`` was not chosen
because it changes applied values even inside the box (its quadratic zone reaches
~20 Nm/rad below the upper bound), reflects samples (so the applied points are not
the paper's Gaussian samples) and, with bounds, caps the step size at a third of the
range (σ0 = 150 > 400/3). As the tutorial recommends for repair-based box handling, a
sample outside the box is ranked with a penalty on its distance to the box, which
keeps the distribution from drifting out over the flat, clipped cost outside it::

    ranking value = cost + (max(costs) − min(costs)) · mean_i((x_i − clip(x_i)) / s_i)²

where ``s_i = σ√C_ii`` is the distribution's std in coordinate i. The penalty is zero
for feasible samples (their costs go to pycma unchanged) and invariant to any
increasing affine change of the cost scale. :attr:`CMAESOptimizer.mean` is pycma's mean
clipped into the box (what the engine applies as "last mean"); :attr:`covariance` is
σ²C of the (unclipped) sampling distribution in the same coordinates.

Randomness: every normal draw comes from a private ``numpy.random.Generator`` (PCG64)
seeded with the ``seed`` argument; numpy's global random state is never read or
advanced, so other numpy randomness in the process changes nothing.

Snapshot payload (after the header of :mod:`hilo_protocol.optimizer.base`): a pickle
(protocol 5) of a dict with ``settings`` (dict), ``seed``, ``cma_version``,
``generation``, ``pending`` (candidate tuples or None), ``pending_x`` (the sampled
arrays or None) and ``es`` (pycma's ``CMAEvolutionStrategy``, including our
generator's state). Restoring needs the same pycma version to be bit-exact.
"""

from __future__ import annotations

import logging
import pickle
from collections.abc import Sequence
from dataclasses import asdict
from typing import ClassVar

import numpy as np

from hilo_protocol.optimizer import _box, _pycma
from hilo_protocol.optimizer.base import (
    Candidate,
    Optimizer,
    OptimizerSettings,
    pack_snapshot,
    pending_from_state,
    pending_to_state,
)

__all__ = ["PRESETS", "CMAESOptimizer"]

log = logging.getLogger(__name__)

#: Accepted values of ``OptimizerSettings.preset``.
PRESETS: tuple[str, ...] = ("paper", "pycma")
_PICKLE_PROTOCOL = 5


class CMAESOptimizer(Optimizer):
    """CMA-ES over the bounded stiffness box, pycma underneath (see the module docs)."""

    name: ClassVar[str] = "cmaes"

    def __init__(self, settings: OptimizerSettings, seed: int) -> None:
        """A fresh optimiser at generation 0; ``seed`` fixes every random draw."""
        if settings.preset not in PRESETS:
            raise ValueError(f"unknown optimizer.preset {settings.preset!r} for cmaes; "
                             f"available: {', '.join(PRESETS)}")
        self._settings = settings
        self._seed = _box.check_seed(seed)
        self._lower = np.array(settings.lower)
        self._upper = np.array(settings.upper)
        if settings.preset == "paper":
            options = _pycma.paper_options(settings.dimension, settings.popsize,
                                           settings.c_mean, self._seed)
        else:
            options = _pycma.pycma_options(settings.popsize, settings.c_mean, self._seed)
        self._es = _pycma.CMAEvolutionStrategy(list(settings.mean0), settings.sigma0, options)
        self._generation = 0
        self._pending: tuple[Candidate, ...] | None = None
        self._pending_x: list[np.ndarray] | None = None

    # -- the ask/tell cycle -----------------------------------------------------------
    def ask(self) -> list[Candidate]:
        """The next generation's λ candidates (the same ones until :meth:`tell`)."""
        if self._pending is None:
            xs = [np.array(x, dtype=float) for x in self._es.ask()]
            if not all(np.all(np.isfinite(x)) for x in xs):
                raise RuntimeError("CMA-ES sampled a non-finite stiffness; the state is corrupt")
            g = self._generation + 1
            self._pending = tuple(
                Candidate(generation=g, index=k, sampled=tuple(float(v) for v in x),
                          applied=tuple(float(v) for v in self._clip(x)))
                for k, x in enumerate(xs))
            self._pending_x = xs
        return list(self._pending)

    def tell(self, costs: Sequence[float] | np.ndarray) -> None:
        """Complete the pending generation; ValueError if none is pending or costs are bad."""
        if self._pending is None or self._pending_x is None:
            raise ValueError(f"no pending generation to tell (generation {self._generation} "
                             "was the last told): call ask() first")
        values = _box.check_costs(costs, len(self._pending))
        ranking = self._ranking_values(values)
        self._es.tell(self._pending_x, [float(v) for v in ranking], check_points=False)
        self._generation += 1
        self._pending = None
        self._pending_x = None

    def _clip(self, x: np.ndarray) -> np.ndarray:
        return _box.clip(x, self._lower, self._upper)

    def _ranking_values(self, costs: np.ndarray) -> np.ndarray:
        """Costs plus the distance-to-box penalty of infeasible samples (module docs)."""
        assert self._pending_x is not None
        return _box.ranking_values(costs, np.array(self._pending_x), self._lower, self._upper,
                                   lambda: np.sqrt(np.diag(self.covariance)))

    # -- state --------------------------------------------------------------------
    @property
    def generation(self) -> int:
        """Number of generations told so far."""
        return self._generation

    @property
    def pending(self) -> bool:
        """True between :meth:`ask` and :meth:`tell`."""
        return self._pending is not None

    @property
    def mean(self) -> np.ndarray:
        """pycma's distribution mean clipped into the bounds (the "last mean")."""
        return self._clip(np.array(self._es.mean, dtype=float))

    @property
    def sigma(self) -> float:
        """Overall step size σ."""
        return float(self._es.sigma)

    @property
    def covariance(self) -> np.ndarray:
        """σ²C of the sampling distribution (n×n)."""
        scaling = np.broadcast_to(np.asarray(self._es.sigma_vec.scaling, dtype=float),
                                  (self._settings.dimension,))
        c = np.array(self._es.sm.covariance_matrix, dtype=float)
        return self._es.sigma ** 2 * (scaling[:, None] * c * scaling[None, :])

    def learning_rates(self) -> dict[str, float | list[float]]:
        """Effective values used by pycma's update (positive weights only)."""
        return _pycma.effective_parameters(self._es)

    # -- persistence ----------------------------------------------------------------
    def save(self) -> bytes:
        """The whole state (pycma incl. its generator, generation, pending population)."""
        payload = {
            "settings": asdict(self._settings),
            "seed": self._seed,
            "cma_version": _pycma.CMA_VERSION,
            "generation": self._generation,
            "pending": pending_to_state(self._pending),
            "pending_x": self._pending_x,
            "es": self._es,
        }
        return pack_snapshot(self.name, pickle.dumps(payload, protocol=_PICKLE_PROTOCOL))

    @classmethod
    def _restore(cls, payload: bytes) -> CMAESOptimizer:
        try:
            state = pickle.loads(payload)
            settings = OptimizerSettings(**state["settings"])
            es = state["es"]
            generation = int(state["generation"])
        except Exception as exc:  # any unreadable payload is one clear error
            raise ValueError(f"damaged cmaes optimiser snapshot ({exc})") from exc
        if state.get("cma_version") != _pycma.CMA_VERSION:
            log.warning("optimiser snapshot was written with pycma %s, running %s: the "
                        "continuation may differ", state.get("cma_version"), _pycma.CMA_VERSION)
        _pycma.rehash_archives(es)
        self = cls.__new__(cls)
        self._settings = settings
        self._seed = int(state["seed"])
        self._lower = np.array(settings.lower)
        self._upper = np.array(settings.upper)
        self._es = es
        self._generation = generation
        pending = state["pending"]
        self._pending = pending_from_state(pending)
        self._pending_x = state["pending_x"]
        return self
