"""Compile a protocol's timeline for one day into a plan of steps with stable ids.

Ids read like the lab talks: ``d1/familiarisation``, ``d1/bout3/trial5``,
``d1/bout3/break``, ``d1/validation/round2/best``, ``d1/final/no_assistance``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from hilo_protocol.config.schema import Condition, Phase, ProtocolConfig
from hilo_protocol.seeds import derive_seed


class StepKind(StrEnum):
    """What a step does."""

    TRIAL = "trial"
    BREAK = "break"


@dataclass(frozen=True)
class Step:
    """One step of a day's plan."""

    id: str
    day: int
    kind: StepKind
    phase: Phase
    duration_s: float
    discard_s: float = 0.0
    condition: Condition | None = None  # None for optimisation trials (a candidate)
    bout: int | None = None
    trial: int | None = None  # 1-based index of the trial in its bout
    generation: int | None = None  # global generation number (1-based, across days)
    round: int | None = None

    @property
    def is_trial(self) -> bool:
        """True for walking trials, False for breaks."""
        return self.kind == StepKind.TRIAL


@dataclass(frozen=True)
class DayPlan:
    """The steps of one day, and the validation order that was drawn for it."""

    day: int
    steps: tuple[Step, ...]
    validation_order: tuple[tuple[Condition, ...], ...]

    @property
    def duration_s(self) -> float:
        """Total planned duration of the day's steps."""
        return float(sum(s.duration_s for s in self.steps))

    def index(self, step_id: str) -> int:
        """Position of ``step_id`` in the plan."""
        return [s.id for s in self.steps].index(step_id)


def validation_order(protocol: ProtocolConfig, participant: str, day: int
                     ) -> tuple[tuple[Condition, ...], ...]:
    """The order of validation conditions in each round, seeded by study, participant, day."""
    v = protocol.validation
    rng = np.random.default_rng(derive_seed("validation", protocol.name, participant, day))
    rounds = []
    for _ in range(v.rounds):
        order = list(v.conditions)
        if v.randomise:
            order = [order[i] for i in rng.permutation(len(order))]
        rounds.append(tuple(order))
    return tuple(rounds)


def first_generation(protocol: ProtocolConfig, day: int) -> int:
    """Global number of the first generation of ``day`` (generations count on across days)."""
    per_day = protocol.optimisation.bouts_per_day if Phase.optimisation in protocol.sequence else 0
    return (day - 1) * per_day + 1


def compile_day(protocol: ProtocolConfig, participant: str, day: int,
                popsize: int) -> DayPlan:
    """The plan of ``day`` for ``participant``; ``popsize`` trials make a bout."""
    steps: list[Step] = []
    order = validation_order(protocol, participant, day)
    d = f"d{day}"
    for phase in protocol.sequence:
        if phase == Phase.familiarisation and day in protocol.familiarisation.days:
            f = protocol.familiarisation
            steps.append(Step(f"{d}/familiarisation", day, StepKind.TRIAL, phase, f.duration_s,
                              0.0, condition=f.condition))
            if f.break_after_s > 0:
                steps.append(Step(f"{d}/familiarisation/break", day, StepKind.BREAK, phase,
                                  f.break_after_s))
        elif phase == Phase.optimisation:
            op = protocol.optimisation
            g0 = first_generation(protocol, day)
            for b in range(1, op.bouts_per_day + 1):
                for t in range(1, popsize + 1):
                    steps.append(Step(f"{d}/bout{b}/trial{t}", day, StepKind.TRIAL, phase,
                                      op.trial_s, op.discard_s, bout=b, trial=t,
                                      generation=g0 + b - 1))
                if op.break_s > 0:
                    steps.append(Step(f"{d}/bout{b}/break", day, StepKind.BREAK, phase,
                                      op.break_s, bout=b))
        elif phase == Phase.validation:
            v = protocol.validation
            for r, conditions in enumerate(order, start=1):
                for cond in conditions:
                    steps.append(Step(f"{d}/validation/round{r}/{cond}", day, StepKind.TRIAL,
                                      phase, v.trial_s, v.discard_s, condition=cond, round=r))
                if r < len(order) and v.break_between_rounds_s > 0:
                    steps.append(Step(f"{d}/validation/round{r}/break", day, StepKind.BREAK,
                                      phase, v.break_between_rounds_s, round=r))
        elif phase == Phase.final:
            fin = protocol.final
            steps.append(Step(f"{d}/final/{fin.condition}", day, StepKind.TRIAL, phase,
                              fin.trial_s, fin.discard_s, condition=fin.condition))
    return DayPlan(day, tuple(steps), order)
