"""A lab's optimiser written from scratch on the seam, ``hilo_protocol.optimizer.Optimizer``:
uniform random search within the bounds, recommending the best stiffness observed.

It implements only what the seam asks of every optimiser — ``ask``, ``tell``,
``generation``, ``pending``, ``mean``, ``save`` and ``_restore`` — and keeps the base's
defaults for what describes a sampling distribution (``sigma``, ``covariance``,
``learning_rates``). ``tests/test_plugins.py`` publishes it by an entry point and runs a
study with it; ``tests/test_optimizer_contract.py`` runs the packaged contract on it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence

import numpy as np

from hilo_protocol.optimizer import Candidate, Optimizer, OptimizerSettings, pack_snapshot


class RandomSearch(Optimizer):
    """Each bout: ``popsize`` stiffnesses drawn uniformly within the bounds."""

    name = "labrandom"

    def __init__(self, settings: OptimizerSettings, seed: int) -> None:
        super().__init__(settings, seed)
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        self._generation = 0
        self._pending: list[Candidate] | None = None
        self._best: tuple[float, tuple[float, ...]] | None = None

    def ask(self) -> list[Candidate]:
        if self._pending is None:
            lower, upper = np.array(self.settings.lower), np.array(self.settings.upper)
            points = self._rng.uniform(lower, upper, size=(self.settings.popsize, lower.size))
            self._pending = [
                Candidate(generation=self._generation + 1, index=i,
                          sampled=tuple(map(float, p)), applied=tuple(map(float, p)))
                for i, p in enumerate(points)]
        return list(self._pending)

    def tell(self, costs: Sequence[float]) -> None:
        if self._pending is None:
            raise ValueError("tell() without a pending generation: ask() first")
        if costs is None or len(costs) != len(self._pending):
            raise ValueError(f"expected {len(self._pending)} costs")
        values = []
        for cost in costs:
            if isinstance(cost, bool) or not isinstance(cost, int | float | np.number):
                raise ValueError(f"a cost must be a number, got {cost!r}")
            if not math.isfinite(float(cost)):
                raise ValueError(f"a cost must be finite, got {cost!r}")
            values.append(float(cost))
        for candidate, cost in zip(self._pending, values, strict=True):
            if self._best is None or cost < self._best[0]:
                self._best = (cost, candidate.applied)
        self._pending = None
        self._generation += 1

    @property
    def generation(self) -> int:
        return self._generation

    @property
    def pending(self) -> bool:
        return self._pending is not None

    @property
    def mean(self) -> np.ndarray:
        """The best stiffness observed (the bounds' middle before any)."""
        if self._best is None:
            return (np.array(self.settings.lower) + np.array(self.settings.upper)) / 2.0
        return np.array(self._best[1])

    def save(self) -> bytes:
        state = {"settings": {**vars(self.settings)}, "seed": self.seed,
                 "rng": self._rng.bit_generator.state, "generation": self._generation,
                 "pending": None if self._pending is None else [
                     [c.generation, c.index, list(c.sampled), list(c.applied)]
                     for c in self._pending],
                 "best": None if self._best is None else [self._best[0],
                                                          list(self._best[1])]}
        return pack_snapshot(self.name, json.dumps(state).encode())

    @classmethod
    def _restore(cls, payload: bytes) -> RandomSearch:
        try:
            state = json.loads(payload)
            opt = cls(OptimizerSettings(**state["settings"]), state["seed"])
            opt._rng.bit_generator.state = state["rng"]
            opt._generation = int(state["generation"])
            pending = state["pending"]
            opt._pending = None if pending is None else [
                Candidate(generation=g, index=i, sampled=tuple(s), applied=tuple(a))
                for g, i, s, a in pending]
            best = state["best"]
            opt._best = None if best is None else (float(best[0]), tuple(best[1]))
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"damaged labrandom snapshot: {exc}") from None
        return opt
