"""Relative regret of recommended stiffnesses, on the simulator's noise-free cost.

For a virtual participant with true (expected) cost ``J`` and true optimum ``J*``, the
relative regret of a recommended stiffness ``K`` is ``(J(K) − J*) / J*``: 0 at the
optimum, 0.1 for a controller that costs the participant 10 % more than the best one.
``J`` is :func:`hilo_protocol.sim.truth.expected_cost` with the run's own path,
controller, limits and cost weights; ``J*`` is the least of the grid optimum
(:func:`~hilo_protocol.sim.truth.true_optimum`) and of ``J`` at every point scored for
that participant, so a regret is never negative.

Which recommendations are scored (:func:`recommendations`): the optimiser's own
(``last mean`` for CMA-ES, the journaled ``recommended`` point otherwise) and, for every
optimiser, the best observed trial; plus the fixed baseline ``K0`` (the controller's
baseline stiffness) as a reference row.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hilo_protocol.clock import SimulatedClock
from hilo_protocol.config.build import build_controller, build_cost_weights, build_reference_path
from hilo_protocol.config.schema import AppConfig
from hilo_protocol.device_context import DeviceContext, DeviceLimits
from hilo_protocol.rehearse.runs import Run
from hilo_protocol.sim import expected_cost, true_optimum

__all__ = ["BASELINE", "TruthTable", "participant_truth", "recommendations", "truth_context"]

#: Label of the fixed-baseline reference row.
BASELINE = "fixed K0"
#: Trials averaged (common random numbers) for each true-cost value.
TRUTH_TRIALS = 4


def truth_context(app: AppConfig) -> DeviceContext:
    """The simulator's context for ``app``'s participant, as the session builds it."""
    return DeviceContext(
        participant_id=app.participant.id, participant_seed=app.participant.seed,
        trained_leg=str(app.participant.trained_leg),
        reference_path=build_reference_path(app.path), controller=build_controller(app),
        limits=DeviceLimits.from_config(app.device.limits), rate_hz=app.device.rate_hz,
        clock=SimulatedClock(), options=dict(app.device.options),
        participant_model=app.participant.model)


def recommendations(run: Run, evaluations: Iterable[int]) -> dict[tuple[str, int], np.ndarray]:
    """``(method label, evaluations) → stiffness`` for one run (module docs)."""
    out: dict[tuple[str, int], np.ndarray] = {}
    own = "last mean" if run.label.startswith("cmaes") else "recommended"
    for n in evaluations:
        rec = run.recommended(n)
        if rec is not None:
            out[f"{run.label} · {own}", n] = rec
        best = run.best_observed(n)
        if best is not None:
            out[f"{run.label} · best observed", n] = best
    return out


@dataclass
class TruthTable:
    """One participant's true costs: the optimum and the cost of every point asked."""

    seed: int
    optimum: tuple[float, float]
    optimum_cost: float
    costs: dict[tuple[float, float], float]

    @property
    def best_cost(self) -> float:
        """J*: the least true cost known for this participant."""
        return min([self.optimum_cost, *self.costs.values()])

    def regret(self, stiffness: Iterable[float]) -> float:
        """Relative regret of a stiffness that is in :attr:`costs`."""
        return (self.costs[_key(stiffness)] - self.best_cost) / self.best_cost


def _key(stiffness: Iterable[float]) -> tuple[float, float]:
    k = [round(float(v), 6) for v in stiffness]
    return k[0], k[1]


def participant_truth(app: AppConfig, points: list[tuple[float, float]]) -> TruthTable:
    """True optimum of ``app``'s participant and the true cost at each of ``points``.

    A pure function of its arguments (deterministic simulation), so it can run in a
    worker process; this is where a rehearsal spends its time.
    """
    context = truth_context(app)
    weights = build_cost_weights(app)
    kwargs: dict[str, Any] = {
        "untrained_stiffness": app.participant.untrained_stiffness, "weights": weights,
        "n_trials": TRUTH_TRIALS, "discard_s": app.protocol.optimisation.discard_s,
        "duration_s": app.protocol.optimisation.trial_s}
    seed = int(app.participant.seed)
    optimum, optimum_cost = true_optimum(seed, context, **kwargs)
    costs = {_key(p): expected_cost(seed, _key(p), context, **kwargs)
             for p in dict.fromkeys(_key(p) for p in points)}
    return TruthTable(seed, optimum, optimum_cost, costs)
