"""CMA-ES with pycma's own noise handler (``cma.NoiseHandler``, Hansen et al. 2009).

Registry name ``cmaes_noise``. The CMA-ES underneath is
:class:`~hilo_protocol.optimizer.cmaes.CMAESOptimizer` itself (presets ``"paper"`` and
``"pycma"``, private seeded generator, box handling, snapshot), run with population
λ' = ``popsize − reevaluations``; this class adds the re-evaluation trials and pycma's
uncertainty measurement on top.

Mapping onto the engine's bouts. The engine runs one generation per bout: it asks all
``popsize`` candidates up front, runs one walking trial per candidate in index order,
then tells all costs at once. A generation here is

- candidates ``0 … λ'−1``: λ' new CMA-ES samples, exactly as ``cmaes`` would draw them
  for a population of λ';
- candidates ``λ' … popsize−1``: ``reevaluations`` (r) re-evaluation trials, the k-th one
  re-evaluating new sample k (k = 0 … r−1), slightly perturbed the way pycma's
  :meth:`cma.NoiseHandler.reeval` perturbs it: ``es.ask(1, x_k, sigma_fac=epsilon)``
  with pycma's default ``epsilon = 1e-7``, i.e. ``x_k + 1e-7·σ·N(0, C)`` (about
  1e-5 Nm/rad for σ = 150: the same stiffness for the device, not bit-equal to ``x_k``).
  Its ``applied`` point is the perturbed point clipped into the box.

Which solutions are re-evaluated. pycma's :meth:`~cma.NoiseHandler.indices` takes the
first ⌈r/2⌉ solutions plus the ⌊r/2⌋ *best* of the remaining ones — that needs the
costs, which are unknown when the engine asks the whole bout. It also rounds a
fractional r with ``np.random.rand()`` (numpy's global random state). Here
``indices`` is overridden with a fitness-independent rule: the first r new samples.
For r = 1 (the default) this is exactly pycma's choice (it re-evaluates the first
solution); for r > 1 it differs only in replacing "best of the rest" by "next in line"
(the samples are i.i.d., so the first r are a uniformly random subset). pycma's own
rationale for the "first" part applies to the whole rule: the first samples are the
earliest, which suits a cost that drifts over time. numpy's global random state is never
read or advanced.

On tell (the order of pycma's ``fmin``): CMA-ES is told the λ' new samples' costs
(ranked with the box penalty of :mod:`hilo_protocol.optimizer.cmaes`); then the noise
handler is called on the new samples, their ranking values and the re-evaluated values
(each re-evaluation's cost plus the same box penalty, with the same scale), which runs
pycma's ``reeval`` → ``update_measure`` (rank changes between the two measurements,
cumulated into ``noiseS``) → ``treat``; σ is multiplied by the factor it returns
(``alphasigma = 1 + 2/(n+10)`` if ``noiseS > 0``, else 1). ``maxevals`` stays 1: the
handler only adapts σ and never asks for more evaluations per candidate (the trial
budget of a bout is fixed). As in pycma's ``fmin``, the re-evaluation costs serve the
noise measurement only and are not told to CMA-ES. Two small differences from ``fmin``:
the perturbation is drawn when the bout is asked, i.e. from the distribution before the
update rather than after it (immaterial at ε = 1e-7), and the re-evaluation comes after
the other new samples' trials, as the engine runs trials in candidate order.

:attr:`~NoiseHandlingCMAESOptimizer.mean` (and the ``recommendation``, the validation's
"last mean") is pycma's mean — its favourite solution, ``es.result.xfavorite`` —
clipped into the box; :attr:`sigma` is σ after the noise factor; :attr:`covariance` is
σ²C of the sampling distribution; :meth:`learning_rates` are pycma's for the population
λ' plus the noise handler's parameters; :meth:`status` reports ``noiseS`` and the last
σ factor.

Snapshot payload (after the header of :mod:`hilo_protocol.optimizer.base`): a pickle
(protocol 5) of a dict with ``settings``, ``seed``, ``cma_version``, ``cmaes`` (the inner
CMA-ES's own :meth:`~CMAESOptimizer.save` bytes, including its pending samples and its
generator), ``handler`` (the ``NoiseHandler``), ``pending`` (candidate tuples or None),
``pending_reeval_x`` (the perturbed points or None) and ``last_factor``. Only load
snapshots you wrote yourself; restoring needs the same pycma version to be bit-exact.
"""

from __future__ import annotations

import logging
import pickle
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from typing import Any, ClassVar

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
from hilo_protocol.optimizer.cmaes import PRESETS, CMAESOptimizer

__all__ = ["MIN_NEW_SAMPLES", "NoiseHandlingCMAESOptimizer", "UpFrontNoiseHandler"]

log = logging.getLogger(__name__)

#: Fewest new CMA-ES samples a generation keeps (λ' = popsize − reevaluations ≥ this).
MIN_NEW_SAMPLES = 4
_PICKLE_PROTOCOL = 5


class UpFrontNoiseHandler(_pycma.cma.NoiseHandler):
    """pycma's ``NoiseHandler`` whose re-evaluated solutions are known before the costs.

    Only :meth:`indices` is replaced (see the module docs): the first ``lam_reeval``
    solutions, without reading the costs and without numpy's global random state.
    Measurement (``reeval``, ``update_measure``) and treatment (``treat``) are pycma's.
    """

    def indices(self, fit: Sequence[float]) -> np.ndarray:
        """The first ``lam_reeval`` indices (fitness-independent; pycma's choice for 1)."""
        return self.reeval_indices(len(fit))

    def reeval_indices(self, popsize: int) -> np.ndarray:
        """Indices of the solutions re-evaluated in a population of ``popsize``."""
        return np.arange(min(int(self.lam_reeval), popsize))


def _check_settings(settings: OptimizerSettings) -> None:
    if settings.preset not in PRESETS:
        raise ValueError(f"unknown optimizer.preset {settings.preset!r} for cmaes_noise; "
                         f"available: {', '.join(PRESETS)}")
    r, most = settings.reevaluations, settings.popsize - MIN_NEW_SAMPLES
    if not 1 <= r <= most:
        raise ValueError(f"optimizer.reevaluations must be between 1 and optimizer.popsize − "
                         f"{MIN_NEW_SAMPLES} = {most} for cmaes_noise (CMA-ES keeps ≥ "
                         f"{MIN_NEW_SAMPLES} new samples a generation), got {r}")


class NoiseHandlingCMAESOptimizer(Optimizer):
    """CMA-ES plus pycma's noise handler, re-evaluations inside each bout (module docs)."""

    name: ClassVar[str] = "cmaes_noise"

    def __init__(self, settings: OptimizerSettings, seed: int) -> None:
        """A fresh optimiser at generation 0; ``seed`` fixes every random draw."""
        _check_settings(settings)
        self._settings = settings
        self._seed = _box.check_seed(seed)
        self._lower = np.array(settings.lower)
        self._upper = np.array(settings.upper)
        inner = replace(settings, name=CMAESOptimizer.name,
                        popsize=settings.popsize - settings.reevaluations)
        self._cma = CMAESOptimizer(inner, self._seed)
        self._handler = UpFrontNoiseHandler(settings.dimension, maxevals=1,
                                            reevals=settings.reevaluations)
        self._pending: tuple[Candidate, ...] | None = None
        self._pending_reeval_x: list[np.ndarray] | None = None
        self._last_factor = 1.0

    # -- the ask/tell cycle -----------------------------------------------------------
    def ask(self) -> list[Candidate]:
        """λ' new samples then the re-evaluations (the same ones until :meth:`tell`)."""
        if self._pending is None:
            new = self._cma.ask()
            xs = self._cma._pending_x
            assert xs is not None
            es = self._cma._es
            reeval_x = [np.array(es.ask(1, xs[i], self._handler.epsilon)[0], dtype=float)
                        for i in self._handler.reeval_indices(len(new))]
            if not all(np.all(np.isfinite(x)) for x in reeval_x):
                raise RuntimeError("CMA-ES sampled a non-finite stiffness; the state is corrupt")
            g, lam = new[0].generation, len(new)
            self._pending = tuple(new) + tuple(
                Candidate(generation=g, index=lam + k, sampled=tuple(float(v) for v in x),
                          applied=tuple(float(v) for v in self._clip(x)))
                for k, x in enumerate(reeval_x))
            self._pending_reeval_x = reeval_x
        return list(self._pending)

    def tell(self, costs: Sequence[float]) -> None:
        """Complete the pending generation; ValueError if none is pending or costs are bad."""
        if self._pending is None or self._pending_reeval_x is None:
            raise ValueError(f"no pending generation to tell (generation {self.generation} "
                             "was the last told): call ask() first")
        values = _box.check_costs(costs, len(self._pending))
        lam = self._settings.popsize - self._settings.reevaluations
        new_costs, reeval_costs = values[:lam], values[lam:]
        xs = list(self._cma._pending_x or [])
        # What CMA-ES ranks (its tell recomputes the same values) and, on the same scale,
        # the re-evaluations: both measured before the update changes σ²C.
        fit = self._cma._ranking_values(new_costs)
        reeval_fit = _box.ranking_values(
            reeval_costs, np.array(self._pending_reeval_x), self._lower, self._upper,
            lambda: np.sqrt(np.diag(self._cma.covariance)), scale=_box.penalty_scale(new_costs))
        self._cma.tell(new_costs)
        factor = self._handler(xs, [float(f) for f in fit],
                               *self._replay(xs, self._pending_reeval_x, reeval_fit))
        self._cma._es.sigma *= factor
        self._last_factor = float(factor)
        self._pending = None
        self._pending_reeval_x = None

    def _replay(self, xs: list[np.ndarray], points: list[np.ndarray], values: np.ndarray
                ) -> tuple[Callable[[np.ndarray], float], Callable[..., list[np.ndarray]]]:
        """``func`` and ``ask`` for ``NoiseHandler.__call__`` that hand back what was measured.

        ``NoiseHandler.reeval`` calls ``func(ask(1, X[i], epsilon)[0])`` once per
        re-evaluated index ``i`` in order; the points were asked (and walked) already.
        """
        order = iter(range(len(points)))
        current: list[int] = []
        expected = self._handler.reeval_indices(len(xs))

        def ask(number: int, xmean: np.ndarray, sigma_fac: float) -> list[np.ndarray]:
            k = next(order)
            if number != 1 or not np.array_equal(xmean, xs[expected[k]]):
                raise RuntimeError("pycma's noise handler re-evaluates another solution "
                                   "than was asked (incompatible pycma version?)")
            current[:] = [k]
            return [points[k]]

        def func(x: Any) -> float:
            return float(values[current[0]])

        return func, ask

    def _clip(self, x: np.ndarray) -> np.ndarray:
        return _box.clip(x, self._lower, self._upper)

    # -- state --------------------------------------------------------------------
    @property
    def generation(self) -> int:
        """Number of generations told so far."""
        return self._cma.generation

    @property
    def pending(self) -> bool:
        """True between :meth:`ask` and :meth:`tell`."""
        return self._pending is not None

    @property
    def mean(self) -> np.ndarray:
        """pycma's mean (its favourite solution) clipped into the bounds."""
        return self._cma.mean

    @property
    def sigma(self) -> float:
        """Overall step size σ, after the noise handler's factor."""
        return self._cma.sigma

    @property
    def covariance(self) -> np.ndarray:
        """σ²C of the sampling distribution (n×n)."""
        return self._cma.covariance

    @property
    def noise_measure(self) -> float:
        """pycma's cumulated noise measure ``noiseS`` (> 0: the ranking is noise-bound)."""
        return float(self._handler.noiseS)

    @property
    def last_sigma_factor(self) -> float:
        """The factor σ was multiplied by at the last tell (1 before the first)."""
        return self._last_factor

    def status(self) -> dict[str, float | str]:
        """The noise handler's measure and the factor σ was last multiplied by."""
        return {"model": "cmaes + noise handler", "noise_measure": self.noise_measure,
                "sigma_factor": self._last_factor}

    def learning_rates(self) -> dict[str, float | list[float]]:
        """pycma's effective rates for the λ' new samples, plus the noise handler's."""
        h = self._handler
        return {**self._cma.learning_rates(),
                "reevaluations": float(self._settings.reevaluations),
                "noise_epsilon": float(h.epsilon), "noise_theta": float(h.theta),
                "noise_cum": float(h.cum), "noise_alphasigma": float(h.alphasigma)}

    # -- persistence ----------------------------------------------------------------
    def save(self) -> bytes:
        """The whole state (inner CMA-ES, noise handler, pending generation)."""
        payload = {
            "settings": asdict(self._settings),
            "seed": self._seed,
            "cma_version": _pycma.CMA_VERSION,
            "cmaes": self._cma.save(),
            "handler": self._handler,
            "pending": pending_to_state(self._pending),
            "pending_reeval_x": self._pending_reeval_x,
            "last_factor": self._last_factor,
        }
        return pack_snapshot(self.name, pickle.dumps(payload, protocol=_PICKLE_PROTOCOL))

    @classmethod
    def _restore(cls, payload: bytes) -> NoiseHandlingCMAESOptimizer:
        try:
            state = pickle.loads(payload)
            settings = OptimizerSettings(**state["settings"])
            inner = Optimizer.load(state["cmaes"])
            handler = state["handler"]
            if not isinstance(inner, CMAESOptimizer) or not isinstance(
                    handler, UpFrontNoiseHandler):
                raise TypeError("unexpected contents")
            pending = state["pending"]
            reeval_x = state["pending_reeval_x"]
            last_factor = float(state["last_factor"])
        except Exception as exc:  # any unreadable payload is one clear error
            raise ValueError(f"damaged cmaes_noise optimiser snapshot ({exc})") from exc
        self = cls.__new__(cls)
        self._settings = settings
        self._seed = int(state["seed"])
        self._lower = np.array(settings.lower)
        self._upper = np.array(settings.upper)
        self._cma = inner
        self._handler = handler
        self._pending = pending_from_state(pending)
        self._pending_reeval_x = reeval_x
        self._last_factor = last_factor
        return self
