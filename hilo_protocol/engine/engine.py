"""The state machine that executes a day's plan against a device, journaling every step.

The engine owns no files but the journal it is given; the journal's events are the only
memory it trusts. Every step is: skip it if the journal says it completed, otherwise
journal its start, run it, journal its end. Observers (console, recorder) are told every
journaled event and every block of samples; they never drive the engine, and one that
raises is detached and journaled (``observer_failed``), never a fault of the trial
(:mod:`hilo_protocol.engine.observers`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hilo_protocol.clock import Clock, SimulatedClock
from hilo_protocol.config.schema import AppConfig, Phase, PromptPoint
from hilo_protocol.core_types import LEGS, SampleBlock, TrialCommand
from hilo_protocol.cost import CostWeights
from hilo_protocol.day_plan import DayPlan, Step, StepKind
from hilo_protocol.drivers.base import DeviceDriver
from hilo_protocol.engine.observers import Observer, ObserverFailure, Observers, Subscriber
from hilo_protocol.engine.operator import AutoOperator, Command, Operator
from hilo_protocol.engine.progress import Progress
from hilo_protocol.errors import (
    DeviceFault,
    SessionInterrupted,
    TrialRejected,
    raise_pending_stop,
)
from hilo_protocol.optimizer import Optimizer
from hilo_protocol.scoring import condition_stiffness, leg_stiffness, score_trial
from hilo_protocol.seeds import derive_seed
from hilo_protocol.storage import events as ev
from hilo_protocol.storage.crash import crashpoint
from hilo_protocol.storage.journal import Event, Journal

log = logging.getLogger(__name__)


@dataclass
class EngineParts:
    """What the engine runs with, built once by the session from the config."""

    app: AppConfig
    plan: DayPlan
    weights: CostWeights
    journal: Journal
    optimizer: Optimizer | None
    driver: DeviceDriver
    save_optimizer: Callable[[Optimizer], None]
    after_trial: Callable[[list[Event]], None]
    #: Told every event and block, in order; a :class:`Subscriber` marks one critical.
    observers: Sequence[Observer | Subscriber] = field(default_factory=list)
    operator: Operator = field(default_factory=AutoOperator)
    clock: Clock = field(default_factory=SimulatedClock)


#: How often a waiting engine looks at the operator's commands (seconds).
POLL_S = 0.1


class Engine:
    """Executes the remaining steps of one day."""

    def __init__(self, parts: EngineParts) -> None:
        self.p = parts
        self.app = parts.app
        self.trained_index = LEGS.index(str(self.app.participant.trained_leg))
        self.current_step: Step | None = None
        self._pause_pending = False  # a pause asked for during a trial, held before the next
        self.observers = Observers(parts.observers, self._journal_failure)
        self._progress = Progress()
        #: Each kind of step's runner. A new kind of step is its runner here and the
        #: compiler of the phase that plans it (``day_plan.PHASE_COMPILERS``).
        self.runners: dict[StepKind, Callable[[Step], None]] = {
            StepKind.TRIAL: self.run_trial, StepKind.BREAK: self.run_break}

    # -- journal + observers ---------------------------------------------------------
    def emit(self, event: ev.JournalEvent) -> Event:
        """Journal an event durably, then tell the observers (isolated: see
        :class:`~hilo_protocol.engine.observers.Observers`); returns the journal's record.

        ``event`` is one of :mod:`~hilo_protocol.storage.events`' dataclasses, so its
        name and fields are checked where it is made.
        """
        record = self.p.journal.append_event(event)
        self.observers.event(record)
        return record

    def _journal_failure(self, failure: ObserverFailure) -> None:
        self.emit(ev.ObserverFailed(day=self.p.plan.day, **failure.fields()))

    @property
    def progress(self) -> Progress:
        """The journal folded into progress (each event once, as the journal grows)."""
        return self._progress.extend(self.p.journal.events)

    # -- the day ---------------------------------------------------------------------
    def run(self) -> None:
        """Run every step of the plan that the journal does not show as completed."""
        for step in self.p.plan.steps:
            if self.progress.is_done(step.id):
                if step.phase == Phase.optimisation and step.is_trial:
                    self._maybe_tell(step)  # a generation scored before a stop, not yet told
                continue
            self.current_step = step  # before the prompt: a pause there names this step
            self._before_step(step)
            self.runners[step.kind](step)
            self.current_step = None
        progress = self.progress
        if self.p.plan.day not in progress.days_completed:
            best = progress.best()
            self.emit(ev.DayCompleted(
                day=self.p.plan.day,
                best=None if best is None else {
                    "step": best["step"], "stiffness": best["trained_stiffness"],
                    "cost": best["cost"]["total"]},
                last_mean=progress.last_mean(), device_state=self.p.driver.state()))

    # -- the operator ------------------------------------------------------------------
    def prompt_for(self, step: Step) -> str | None:
        """The confirmation the protocol asks for before ``step``, if any."""
        return step_prompt(self.app.protocol.prompts, self.p.plan, step)

    def _before_step(self, step: Step) -> None:
        prompt = self.prompt_for(step)
        if prompt is not None:
            self.p.operator.confirm(prompt)
        self._handle_commands(between_steps=True)
        if self._pause_pending:
            self._pause_pending = False
            self.p.driver.safe_state()
            self._wait_for_resume(step)

    def _handle_commands(self, between_steps: bool = False, in_trial: bool = False
                         ) -> Command | None:
        """Act on pending commands; returns ``skip`` or ``reject`` for the caller.

        During a trial (``in_trial``) a pause is held until the trial ends, then the
        engine waits before the next step; elsewhere it pauses at once.
        """
        raise_pending_stop()  # a signal's stop whose own raise was lost (errors.request_stop)
        while (command := self.p.operator.poll()) is not None:
            if command == Command.stop:
                raise SessionInterrupted("operator stop")
            if command == Command.pause:
                if in_trial:
                    self._pause_pending = True
                    continue
                self.p.driver.safe_state()
                self._wait_for_resume(self.current_step)
            elif command == Command.resume:
                self._pause_pending = False
            elif command in (Command.skip, Command.reject) and not between_steps:
                return command
        return None

    def _wait_for_resume(self, step: Step | None) -> None:
        """Hold (device in safe state) until the operator resumes; journaled both ways.

        Waiting for a person is wall-clock time whatever the engine's clock is.
        """
        where = step.id if step is not None else ev.ABSENT
        self.emit(ev.SessionPaused(day=self.p.plan.day, step=where))
        log.info("paused; resume to continue")
        while True:
            raise_pending_stop()
            command = self.p.operator.poll()
            if command == Command.stop:
                raise SessionInterrupted("operator stop")
            if command == Command.resume:
                self.emit(ev.SessionResumed(day=self.p.plan.day, step=where))
                log.info("resumed")
                return
            time.sleep(POLL_S)

    # -- breaks ------------------------------------------------------------------------
    def run_break(self, step: Step) -> None:
        """A break: the participant rests, the device is unloaded.

        A break interrupted earlier resumes with its remaining (wall-clock) time; the
        device's own rest model always rests the planned duration, so a simulated
        participant is the same whether or not the break was interrupted.
        """
        pending = self.progress.pending_start(step.id)
        started_at = float(pending["started_at"]) if pending else time.time()
        if pending is None:
            self.emit(ev.BreakStarted(step=step.id, day=step.day, duration_s=step.duration_s,
                                      started_at=started_at))
        self.p.driver.safe_state()
        self.p.driver.rest(step.duration_s)
        remaining = min(step.duration_s, max(0.0, step.duration_s - (time.time() - started_at)))
        if not isinstance(self.p.clock, SimulatedClock) and pending is None:
            remaining = step.duration_s
        skipped = self._wait(remaining)
        self.emit(ev.BreakCompleted(step=step.id, day=step.day, duration_s=step.duration_s,
                                    rested_s=round(time.time() - started_at, 3),
                                    skipped=skipped, device_state=self.p.driver.state()))

    def _wait(self, seconds: float) -> bool:
        """Let ``seconds`` pass on the clock, polling commands; True if skipped.

        Wall time is polled every ``POLL_S``; simulated time passes at once, after one
        poll (polling it in steps only spent the process's time: 3,000 polls a break)."""
        end = self.p.clock.now() + seconds
        step = math.inf if isinstance(self.p.clock, SimulatedClock) else POLL_S
        while (left := end - self.p.clock.now()) > 0:
            if self._handle_commands() == Command.skip:
                log.info("break skipped by the operator")
                return True
            self.p.clock.sleep(min(step, left))
        return False

    # -- trials ------------------------------------------------------------------------
    def _candidate(self, step: Step) -> dict[str, Any]:
        assert step.generation is not None and step.trial is not None
        record = self.progress.generations.get(step.generation)
        if record is None:
            record = self._ask(step.generation)
        return record.candidates[step.trial - 1]

    def _ask(self, generation: int) -> Any:
        opt = self.p.optimizer
        assert opt is not None
        if opt.generation + 1 != generation:
            raise RuntimeError(f"optimiser is at generation {opt.generation + 1}, "
                               f"the plan at {generation}")
        candidates = opt.ask()
        self.emit(ev.GenerationAsked(generation=generation, candidates=[
            {"index": c.index, "sampled": list(c.sampled), "applied": list(c.applied)}
            for c in candidates]))
        self.p.save_optimizer(opt)
        return self.progress.generations[generation]

    def _trial_setup(self, step: Step) -> tuple[list[float] | None, dict[str, Any]]:
        """The trained leg's stiffness for ``step`` and the fields that identify it."""
        if step.phase == Phase.optimisation:
            cand = self._candidate(step)
            return cand["applied"], {"generation": step.generation, "bout": step.bout,
                                     "candidate": cand["index"], "sampled": cand["sampled"]}
        assert step.condition is not None
        progress = self.progress
        best = progress.best()
        k = condition_stiffness(step.condition, self.app.controller.baseline_stiffness,
                                None if best is None else best["trained_stiffness"],
                                progress.last_mean())
        return k, {"condition": str(step.condition), "round": step.round}

    def run_trial(self, step: Step) -> None:
        """One walking trial: command the device, score the samples, journal the result."""
        trained_k, identity = self._trial_setup(step)
        assisted = trained_k is not None
        participant = self.app.participant
        untrained = participant.untrained_stiffness if assisted else 0.0
        stiffness = leg_stiffness(trained_k or [0.0, 0.0], untrained, self.trained_index)
        attempt = self.progress.aborted.get(step.id, 0) + 1
        self.emit(ev.TrialStarted(step=step.id, day=step.day, phase=str(step.phase),
                                  attempt=attempt, stiffness=stiffness.tolist(), **identity))
        command = TrialCommand(step_id=step.id, duration_s=step.duration_s, stiffness=stiffness,
                               assisted=assisted,
                               seed=derive_seed("trial", self.app.protocol.name,
                                                participant.id, step.id))
        try:
            result = self.p.driver.run_trial(command,
                                             on_block=lambda b: self._samples(step, b))
        except TrialRejected:
            self.p.driver.safe_state()
            self.emit(ev.TrialAborted(step=step.id, day=step.day, attempt=attempt,
                                      reason="rejected by the operator"))
            return self.run_trial(step)
        crashpoint("trial.after_samples")
        if not result.completed:
            self.emit(ev.TrialAborted(step=step.id, day=step.day, attempt=attempt,
                                      reason=result.fault or "device did not complete the trial",
                                      n_samples=len(result.samples),
                                      diagnostics=result.diagnostics))
            raise DeviceFault(result.fault or f"trial {step.id} did not complete")
        cost = score_trial(result.samples, result.stiffness, step.discard_s, self.trained_index,
                           self.app.cost.legs, self.p.weights)
        applied = result.stiffness[self.trained_index]
        completed = self.emit(ev.TrialCompleted(
            step=step.id, day=step.day, phase=str(step.phase),
            attempt=attempt, status="completed", **identity,
            trained_stiffness=[float(applied[0]), float(applied[1])],
            stiffness=np.asarray(result.stiffness).tolist(),
            damping=np.asarray(result.damping).tolist(),
            cost={"total": cost.total, "effort": cost.effort, "tracking": cost.tracking,
                  "stiffness": cost.stiffness},
            n_samples=len(result.samples), discard_s=step.discard_s,
            diagnostics=result.diagnostics,
            device_state=self.p.driver.state()))
        if self.app.protocol.review and not self.p.operator.review(completed):
            self.emit(ev.TrialRejected(step=step.id, day=step.day, attempt=attempt,
                                       reason="rejected by the operator"))
            return self.run_trial(step)
        self.p.after_trial(self.p.journal.events)
        if step.phase == Phase.optimisation:
            self._maybe_tell(step)

    def _samples(self, step: Step, block: SampleBlock) -> None:
        self.observers.samples(step, block)
        if self._handle_commands(in_trial=True) == Command.reject:
            raise TrialRejected(step.id)

    def _maybe_tell(self, step: Step) -> None:
        assert step.generation is not None
        progress = self.progress
        record = progress.generations[step.generation]
        costs = progress.generation_costs(step.generation)
        if record.told or len(costs) < len(record.candidates):
            return
        opt = self.p.optimizer
        assert opt is not None
        ordered = [costs[i] for i in range(len(record.candidates))]
        tell_optimizer(opt, step.generation, ordered)
        self.emit(ev.GenerationTold(
            generation=step.generation, costs=ordered, mean=[float(x) for x in opt.mean],
            sigma=float(opt.sigma), covariance=np.asarray(opt.covariance).tolist(),
            recommended=[float(x) for x in opt.recommendation], status=opt.status()))
        self.p.save_optimizer(opt)


def step_prompt(prompts: list[PromptPoint], plan: DayPlan, step: Step) -> str | None:
    """The prompt the operator sees before ``step`` of ``plan`` (None if not asked).

    Shared by the engine and the plan preview, so the preview shows the same prompts.
    """
    if step.phase == Phase.familiarisation and step.is_trial:
        point, text = PromptPoint.familiarisation, "start familiarisation"
    elif step.phase == Phase.optimisation and step.trial == 1:
        point, text = PromptPoint.bout, f"start bout {step.bout}"
    elif (step.phase == Phase.validation and step.is_trial and step.round is not None
          and step.id.endswith(f"round{step.round}/{plan.validation_order[step.round - 1][0]}")):
        point, text = PromptPoint.validation, f"start validation round {step.round}"
    elif step.phase == Phase.final:
        point, text = PromptPoint.final, "start the final trial"
    else:
        return None
    return f"participant ready? Enter to {text}" if point in set(prompts) else None


def tell_optimizer(opt: Optimizer, generation: int, costs: list[float]) -> None:
    """Tell ``opt`` the costs of ``generation`` (it must be the one it has pending)."""
    if not opt.pending or opt.generation + 1 != generation:
        raise RuntimeError(f"optimiser cannot take generation {generation}'s costs "
                           f"(it has told {opt.generation}, pending={opt.pending})")
    opt.tell(costs)
