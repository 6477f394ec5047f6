"""The recommended optimiser: the paper's CMA-ES, recommending from a surrogate of the cost.

Registry name ``surrogate`` (``optimizer=surrogate``). The participant walks exactly
what the CMA-ES of the paper would have them walk — the candidates of every bout are
those of :class:`~hilo_protocol.optimizer.cmaes.CMAESOptimizer` with the same settings
and seed, bit for bit — so the protocol, its safety and its timeline are the paper's.
What changes is the *recommendation*, the stiffness validated as ``last_mean`` and
carried into the next day: instead of the CMA-ES mean (which moves by noisy rankings of
seven trials) or the best single trial (the luckiest of 70 noisy measurements), it is
the minimum of a Gaussian-process model of every trial so far, with a random effect
per bout for the drift between bouts (:mod:`hilo_protocol.optimizer.gp`).

Before ``settings.surrogate_after`` generations are told, the recommendation is the
CMA-ES mean (a model of few trials is worse than the mean). :meth:`status` reports
the model's predicted cost at the recommendation, its relative uncertainty and its
hyperparameters; the engine journals them with each told generation and the console
shows them.

Snapshot payload: a pickle of ``settings``, ``seed``, the inner CMA-ES snapshot (bytes)
and the history of applied stiffnesses, costs and generations. The model is
deterministic, so it is refitted on load rather than stored.
"""

from __future__ import annotations

import pickle
from collections.abc import Sequence
from dataclasses import asdict, replace
from typing import Any, ClassVar

import numpy as np

from hilo_protocol.optimizer.base import (
    Candidate,
    Optimizer,
    OptimizerSettings,
    pack_snapshot,
)
from hilo_protocol.optimizer.cmaes import CMAESOptimizer
from hilo_protocol.optimizer.gp import fit_surrogate, recommend

__all__ = ["SurrogateCMAESOptimizer"]

_PICKLE_PROTOCOL = 5


class SurrogateCMAESOptimizer(Optimizer):
    """Paper CMA-ES sampling, recommendation from a bout-aware GP surrogate (module docs)."""

    name: ClassVar[str] = "surrogate"

    def __init__(self, settings: OptimizerSettings, seed: int) -> None:
        """A fresh optimiser; ``seed`` fixes the CMA-ES draws (the model has none)."""
        self._settings = settings
        self._cma = CMAESOptimizer(replace(settings, name="cmaes"), seed)
        self._points: list[tuple[float, ...]] = []
        self._costs: list[float] = []
        self._bouts: list[int] = []
        self._status: dict[str, float | str] = {}
        self._recommendation: np.ndarray | None = None

    # -- ask/tell -------------------------------------------------------------------
    def ask(self) -> list[Candidate]:
        """The paper's CMA-ES candidates for the next generation."""
        return self._cma.ask()

    def tell(self, costs: Sequence[float]) -> None:
        """Tell CMA-ES, add the trials to the history and refit the surrogate."""
        pending = self._cma.ask() if self._cma.pending else None
        self._cma.tell(costs)  # validates the costs; raises before anything changes
        assert pending is not None
        for candidate, cost in zip(pending, costs, strict=True):
            self._points.append(candidate.applied)
            self._costs.append(float(cost))
            self._bouts.append(candidate.generation)
        self._refit()

    def _refit(self) -> None:
        self._recommendation, self._status = None, {}
        if self.generation < max(self._settings.surrogate_after, 1) or min(self._costs) <= 0:
            return
        fit = fit_surrogate(np.array(self._points), np.array(self._costs),
                            np.array(self._bouts), np.array(self._settings.lower),
                            np.array(self._settings.upper))
        point, cost, uncertainty = recommend(fit)
        self._recommendation = point
        self._status = {"model": "gp", "predicted_cost": cost, "uncertainty": uncertainty,
                        "lengthscale_hip": fit.lengthscale[0],
                        "lengthscale_knee": fit.lengthscale[-1], "noise_ratio": fit.noise_ratio,
                        "bout_ratio": fit.bout_ratio}

    # -- state ----------------------------------------------------------------------
    @property
    def seed(self) -> int:
        """The seed of the CMA-ES draws (the model has none)."""
        return self._cma.seed

    @property
    def generation(self) -> int:
        """Number of generations told so far."""
        return self._cma.generation

    @property
    def pending(self) -> bool:
        """True between :meth:`ask` and :meth:`tell`."""
        return self._cma.pending

    @property
    def mean(self) -> np.ndarray:
        """The CMA-ES mean (where the next bout is sampled around)."""
        return self._cma.mean

    @property
    def recommendation(self) -> np.ndarray:
        """The surrogate's minimum once it recommends, else the CMA-ES mean."""
        return self.mean if self._recommendation is None else self._recommendation.copy()

    def status(self) -> dict[str, float | str]:
        """The model's prediction at the recommendation and its hyperparameters."""
        return dict(self._status) or {"model": "cmaes mean (too few bouts for the model)"}

    @property
    def sigma(self) -> float:
        """The CMA-ES step size σ."""
        return self._cma.sigma

    @property
    def covariance(self) -> np.ndarray:
        """σ²C of the CMA-ES sampling distribution."""
        return self._cma.covariance

    def learning_rates(self) -> dict[str, float | list[float]]:
        """The CMA-ES learning rates (the model has no learning rates)."""
        return self._cma.learning_rates()

    # -- persistence ----------------------------------------------------------------
    def save(self) -> bytes:
        """The whole state: the inner CMA-ES snapshot and the trial history."""
        payload: dict[str, Any] = {
            "settings": asdict(self._settings), "cma": self._cma.save(),
            "points": self._points, "costs": self._costs, "bouts": self._bouts,
        }
        return pack_snapshot(self.name, pickle.dumps(payload, protocol=_PICKLE_PROTOCOL))

    @classmethod
    def _restore(cls, payload: bytes) -> SurrogateCMAESOptimizer:
        try:
            state = pickle.loads(payload)
            settings = OptimizerSettings(**state["settings"])
            cma = Optimizer.load(state["cma"])
            points = [tuple(float(v) for v in p) for p in state["points"]]
            costs = [float(c) for c in state["costs"]]
            bouts = [int(b) for b in state["bouts"]]
        except Exception as exc:  # any unreadable payload is one clear error
            raise ValueError(f"damaged surrogate optimiser snapshot ({exc})") from exc
        if not isinstance(cma, CMAESOptimizer):
            raise ValueError("damaged surrogate optimiser snapshot (inner optimiser)")
        self = cls.__new__(cls)
        self._settings, self._cma = settings, cma
        self._points, self._costs, self._bouts = points, costs, bouts
        self._refit()
        return self
