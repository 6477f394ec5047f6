"""What the journal says has happened: a pure reconstruction used to resume.

Nothing here reads files or touches a device; :func:`progress_from_events` folds the
journal's events into a :class:`Progress`, and :meth:`Progress.extend` folds in only the
events a growing journal gained since (the engine and the console keep one
:class:`Progress` each and never fold a journal twice).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import Event


@dataclass
class GenerationRecord:
    """One generation as journaled: its candidates, and its costs once told."""

    generation: int
    candidates: list[dict[str, Any]]
    told: bool = False
    #: The optimiser's recommendation once told (its mean for CMA-ES).
    mean: list[float] | None = None
    #: The ``generation_told`` event itself (costs, mean, sigma, covariance, status).
    told_event: Event | None = None


@dataclass
class Progress:
    """Everything resume needs, folded from the journal."""

    completed: dict[str, Event] = field(default_factory=dict)  # step id → trial/break event
    started: dict[str, Event] = field(default_factory=dict)  # step id → last *_started event
    aborted: dict[str, int] = field(default_factory=dict)  # step id → attempts aborted
    generations: dict[int, GenerationRecord] = field(default_factory=dict)
    plans: dict[int, Event] = field(default_factory=dict)  # day → day_planned event
    days_completed: set[int] = field(default_factory=set)
    day_results: dict[int, Event] = field(default_factory=dict)  # day → day_completed event
    device_state: dict[str, Any] | None = None
    first_session: Event | None = None
    sessions: int = 0
    #: How many events, oldest first, are folded in.
    folded: int = 0

    def apply(self, event: Event) -> None:
        """Fold in the next event of the journal."""
        _apply(self, event)
        self.folded += 1

    def extend(self, events: Sequence[Event]) -> Progress:
        """Fold in the events of ``events`` past the first :attr:`folded` — those a
        journal's list gained since this progress last saw it — and return ``self``."""
        if len(events) < self.folded:
            raise ValueError(f"the journal has {len(events)} events, fewer than the "
                             f"{self.folded} already folded: it is not the same journal")
        for event in events[self.folded:]:
            self.apply(event)
        return self

    def is_done(self, step_id: str) -> bool:
        """True if the step completed."""
        return step_id in self.completed

    def pending_start(self, step_id: str) -> Event | None:
        """The start event of a step that started but neither completed nor was aborted."""
        start = self.started.get(step_id)
        if start is None or step_id in self.completed:
            return None
        return start

    def optimisation_trials(self) -> list[Event]:
        """Completed optimisation trials in the order they ran."""
        return [e for e in self.completed.values()
                if e["event"] == EventName.trial_completed and e.get("generation") is not None]

    def best(self) -> Event | None:
        """The optimisation trial with the lowest observed cost (first one on ties)."""
        trials = self.optimisation_trials()
        return min(trials, key=lambda e: e["cost"]["total"]) if trials else None

    def last_mean(self) -> list[float] | None:
        """The optimiser's recommendation after the last told generation (its mean for
        CMA-ES; journals written before recommendations were journaled: the mean)."""
        last = self.last_told()
        return last.mean if last is not None else None

    def last_told(self) -> GenerationRecord | None:
        """The generation told last (the highest told), if any."""
        told = [g for g in self.generations.values() if g.told]
        return max(told, key=lambda g: g.generation) if told else None

    def completed_trials(self, phase: str | None = None) -> list[Event]:
        """The ``trial_completed`` events of the trials that count (rejected attempts are
        left out), in the order they completed; only ``phase``'s if given."""
        return [e for e in self.completed.values() if e["event"] == EventName.trial_completed
                and (phase is None or e.get("phase") == phase)]

    def generation_costs(self, generation: int) -> dict[int, float]:
        """Candidate index → cost of the completed trials of ``generation``."""
        return {e["candidate"]: e["cost"]["total"] for e in self.optimisation_trials()
                if e["generation"] == generation}


def _apply(p: Progress, e: Event) -> None:
    kind = e["event"]
    if kind == EventName.session_started:
        p.sessions += 1
        p.first_session = p.first_session or e
    elif kind == EventName.day_planned:
        p.plans[e["day"]] = e
    elif kind in (EventName.trial_started, EventName.break_started):
        p.started[e["step"]] = e
    elif kind in (EventName.trial_completed, EventName.break_completed):
        p.completed[e["step"]] = e
        p.device_state = e.get("device_state", p.device_state)
    elif kind == EventName.trial_rejected:
        p.completed.pop(e["step"], None)
        p.aborted[e["step"]] = p.aborted.get(e["step"], 0) + 1
    elif kind == EventName.trial_aborted:
        p.aborted[e["step"]] = p.aborted.get(e["step"], 0) + 1
        p.started.pop(e["step"], None)
    elif kind == EventName.generation_asked:
        p.generations[e["generation"]] = GenerationRecord(e["generation"], e["candidates"])
    elif kind == EventName.generation_told:
        record = p.generations[e["generation"]]
        record.told, record.mean = True, e.get("recommended", e["mean"])
        record.told_event = e
    elif kind == EventName.day_completed:
        p.days_completed.add(e["day"])
        p.day_results[e["day"]] = e
        p.device_state = e.get("device_state", p.device_state)


def progress_from_events(events: list[Event]) -> Progress:
    """Fold journal events, oldest first, into a :class:`Progress`."""
    return Progress().extend(events)
