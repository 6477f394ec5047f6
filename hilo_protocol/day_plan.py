"""Compile a protocol's timeline for one day into a plan of steps with stable ids.

Ids read like the lab talks: ``d1/familiarisation``, ``d1/bout3/trial5``,
``d1/bout3/break``, ``d1/validation/round2/best``, ``d1/final/no_assistance``.
"""

from __future__ import annotations

from collections.abc import Callable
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


@dataclass(frozen=True)
class DayContext:
    """What a phase compiler is given: the protocol and the day it compiles."""

    protocol: ProtocolConfig
    day: int
    popsize: int  # trials in a bout
    validation_order: tuple[tuple[Condition, ...], ...]

    @property
    def prefix(self) -> str:
        """The day's part of every step id (``d1``)."""
        return f"d{self.day}"


#: A phase's compiler: the steps the phase adds to a day (none, on a day it skips).
PhaseCompiler = Callable[[DayContext], list[Step]]
#: Every phase's compiler (:func:`phase_compiler` adds one): a new phase is a compiler,
#: a config class and, for a new kind of step, the engine's runner of that kind.
PHASE_COMPILERS: dict[Phase, PhaseCompiler] = {}


def phase_compiler(phase: Phase) -> Callable[[PhaseCompiler], PhaseCompiler]:
    """Register the decorated function as ``phase``'s compiler."""
    def register(compiler: PhaseCompiler) -> PhaseCompiler:
        if phase in PHASE_COMPILERS:
            raise ValueError(f"phase {phase} has two compilers")
        PHASE_COMPILERS[phase] = compiler
        return compiler
    return register


@phase_compiler(Phase.familiarisation)
def familiarisation_steps(ctx: DayContext) -> list[Step]:
    """One trial at the familiarisation condition (and its break), on the days listed."""
    f = ctx.protocol.familiarisation
    if ctx.day not in f.days:
        return []
    d = ctx.prefix
    steps = [Step(f"{d}/familiarisation", ctx.day, StepKind.TRIAL, Phase.familiarisation,
                  f.duration_s, 0.0, condition=f.condition)]
    if f.break_after_s > 0:
        steps.append(Step(f"{d}/familiarisation/break", ctx.day, StepKind.BREAK,
                          Phase.familiarisation, f.break_after_s))
    return steps


@phase_compiler(Phase.optimisation)
def optimisation_steps(ctx: DayContext) -> list[Step]:
    """The day's bouts: a generation of ``popsize`` trials each, a break after each."""
    op, d = ctx.protocol.optimisation, ctx.prefix
    g0 = first_generation(ctx.protocol, ctx.day)
    steps: list[Step] = []
    for b in range(1, op.bouts_per_day + 1):
        for t in range(1, ctx.popsize + 1):
            steps.append(Step(f"{d}/bout{b}/trial{t}", ctx.day, StepKind.TRIAL,
                              Phase.optimisation, op.trial_s, op.discard_s, bout=b, trial=t,
                              generation=g0 + b - 1))
        if op.break_s > 0:
            steps.append(Step(f"{d}/bout{b}/break", ctx.day, StepKind.BREAK, Phase.optimisation,
                              op.break_s, bout=b))
    return steps


@phase_compiler(Phase.validation)
def validation_steps(ctx: DayContext) -> list[Step]:
    """The validation rounds in the day's drawn order, a break between rounds."""
    v, d, order = ctx.protocol.validation, ctx.prefix, ctx.validation_order
    steps: list[Step] = []
    for r, conditions in enumerate(order, start=1):
        for cond in conditions:
            steps.append(Step(f"{d}/validation/round{r}/{cond}", ctx.day, StepKind.TRIAL,
                              Phase.validation, v.trial_s, v.discard_s, condition=cond, round=r))
        if r < len(order) and v.break_between_rounds_s > 0:
            steps.append(Step(f"{d}/validation/round{r}/break", ctx.day, StepKind.BREAK,
                              Phase.validation, v.break_between_rounds_s, round=r))
    return steps


@phase_compiler(Phase.final)
def final_steps(ctx: DayContext) -> list[Step]:
    """The day's last trial."""
    fin = ctx.protocol.final
    return [Step(f"{ctx.prefix}/final/{fin.condition}", ctx.day, StepKind.TRIAL, Phase.final,
                 fin.trial_s, fin.discard_s, condition=fin.condition)]


def compile_day(protocol: ProtocolConfig, participant: str, day: int,
                popsize: int) -> DayPlan:
    """The plan of ``day`` for ``participant``; ``popsize`` trials make a bout: each phase
    of ``protocol.sequence`` in turn, compiled by its :data:`PHASE_COMPILERS` entry."""
    order = validation_order(protocol, participant, day)
    ctx = DayContext(protocol, day, popsize, order)
    steps = [step for phase in protocol.sequence for step in PHASE_COMPILERS[phase](ctx)]
    return DayPlan(day, tuple(steps), order)
