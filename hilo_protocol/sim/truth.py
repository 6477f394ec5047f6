"""What a real participant cannot tell: the expected cost of a stiffness, and its optimum.

:func:`expected_cost` is the mean of Eq. 1 over ``n_trials`` simulated trials with common
random numbers (trial seeds ``seed, seed + 1, ...`` for every stiffness), for a rested
participant in a fixed learned state, already used to the stiffness (its guidance and
felt stiffness at their steady state for it) — the noise-free landscape an optimiser is
scored on. :func:`true_optimum` finds its minimum (grid, then pattern search).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from hilo_protocol.cost import CostWeights, Normalisation, TrialCost, kept_samples, trial_cost
from hilo_protocol.device_context import DeviceContext
from hilo_protocol.sim.model import SimState, learn_minute
from hilo_protocol.sim.participant import Participant, draw_participant
from hilo_protocol.sim.path_search import PathTables
from hilo_protocol.sim.trial import TrialSimulation, bus_steps

#: The default grid of :func:`true_optimum` (Nm/rad), for each of hip and knee.
DEFAULT_GRID = tuple(float(k) for k in range(0, 401, 50))


def practised_state(minutes: float = 10.0) -> SimState:
    """A rested participant after ``minutes`` of practice (e.g. familiarisation)."""
    state = SimState()
    for _ in range(int(minutes)):
        learn_minute(state)
    return state


def guidance_target(participant: Participant, joint: int, stiffness: float) -> float:
    """The steady-state guidance ``g`` of a joint at a (felt) stiffness (see ``loop``)."""
    p = participant
    return 1.0 - p.guidance_max * (1.0 - math.exp(-stiffness / p.guidance_stiffness[joint]))


def adapted_state(participant: Participant, stiffness: np.ndarray,
                  state: SimState) -> SimState:
    """``state`` with the co-adaptation at its steady state for ``stiffness`` (2, 2)."""
    s = state.copy()
    k = np.clip(np.asarray(stiffness, dtype=float).reshape(2, 2), 0.0, None)
    s.felt_stiffness = k.tolist()
    s.guidance = [[guidance_target(participant, j, float(k[leg, j])) for j in (0, 1)]
                  for leg in (0, 1)]
    return s


def expected_cost(participant_seed: int, stiffness: Sequence[float], context: DeviceContext,
                  **kwargs: object) -> float:
    """Mean Eq. 1 cost of the trained leg's ``stiffness`` = (hip, knee), Nm/rad: the
    total of :func:`expected_terms` (same arguments)."""
    return expected_terms(participant_seed, stiffness, context, **kwargs).total  # type: ignore[arg-type]


def expected_terms(participant_seed: int, stiffness: Sequence[float], context: DeviceContext,
                   *, untrained_stiffness: float = 50.0, weights: CostWeights | None = None,
                   n_trials: int = 4, duration_s: float = 60.0, discard_s: float = 15.0,
                   state: SimState | None = None, seed: int = 0,
                   assisted: bool = True, model: str | None = None) -> TrialCost:
    """The mean weighted terms of Eq. 1 for the trained leg's ``stiffness`` = (hip, knee).

    The cost is the paper's, as the engine scores a trial: torque and tracking error of
    the trained leg after ``discard_s``, and the sum of all four stiffnesses; ``weights``
    default to the paper's with the shipped ``normalisation=squared``.
    ``state`` defaults to :func:`practised_state`; the participant is taken as used to
    the stiffness (:func:`adapted_state`), and each trial starts from that same state.
    ``model`` is the human model (default: the context's ``participant_model``). The
    device measures and applies in the steps of the context's options
    (:func:`~hilo_protocol.sim.trial.bus_steps`), as the sim driver's trials do.
    """
    weights = weights or CostWeights(normalisation=Normalisation.SQUARED)  # the config's
    participant = draw_participant(participant_seed,
                                   model or context.participant_model)
    tables = PathTables.cached(context.reference_path)
    k = np.full((2, 2), float(untrained_stiffness))
    k[context.trained_index] = np.asarray(stiffness, dtype=float)
    k = np.clip(k, 0.0, context.limits.max_stiffness)
    applied = k if assisted else np.zeros((2, 2))
    start = adapted_state(participant, applied, state if state is not None else practised_state())
    leg = context.trained_index
    angle_step, torque_step = bus_steps(context.options)
    effort = tracking = stiffness_term = 0.0
    for i in range(n_trials):
        sim = TrialSimulation(
            participant, tables, context.controller,
            torque_limit=min(context.controller.torque_limit, context.limits.max_torque),
            rate_hz=context.rate_hz, trained_index=leg, stiffness=k, assisted=assisted,
            duration_s=duration_s, seed=seed + i, state=start,
            ramp_s=context.limits.ramp_s, angle_resolution=angle_step,
            torque_resolution=torque_step,
        )
        samples = sim.run()
        keep = kept_samples(samples.time_s, discard_s)
        cost = trial_cost(samples.torque[keep][:, leg, :], samples.tracking_error[keep][:, leg, :],
                          applied.ravel(), weights)
        effort += cost.effort
        tracking += cost.tracking
        stiffness_term += cost.stiffness
    return TrialCost(effort / n_trials, tracking / n_trials, stiffness_term / n_trials)


def true_optimum(participant_seed: int, context: DeviceContext,
                 grid: Sequence[float] = DEFAULT_GRID, *, n_trials: int = 2,
                 refine_to: float = 6.25, **kwargs: object
                 ) -> tuple[tuple[float, float], float]:
    """The least :func:`expected_cost` found and where: ``((hip, knee), cost)``.

    Every point of ``grid × grid`` is evaluated (the landscape has cliffs where one
    joint has no stiffness and, for some participants, more than one basin), then a
    pattern search refines the best point: its 8 neighbours at half the grid spacing,
    moving while one is better, halving the step down to ``refine_to`` Nm/rad, never
    leaving the grid's box.
    """
    values = sorted(float(v) for v in grid)
    lo, hi = values[0], values[-1]
    cache: dict[tuple[float, float], float] = {}

    def f(h: float, k: float) -> float:
        key = (round(h, 6), round(k, 6))
        if key not in cache:
            cache[key] = expected_cost(participant_seed, key, context,
                                       n_trials=n_trials, **kwargs)  # type: ignore[arg-type]
        return cache[key]

    best = min(((h, k) for h in values for k in values), key=lambda p: f(*p))
    step = (values[1] - values[0]) / 2 if len(values) > 1 else refine_to
    while step >= refine_to:
        around = [(min(max(best[0] + dh * step, lo), hi), min(max(best[1] + dk * step, lo), hi))
                  for dh in (-1, 0, 1) for dk in (-1, 0, 1) if dh or dk]
        better = min(around, key=lambda p: f(*p))
        if f(*better) < f(*best):
            best = better
        else:
            step /= 2
    return (best[0], best[1]), f(*best)
