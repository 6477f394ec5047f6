"""Every journal event name, declared once.

The journal's lines name their event in the ``event`` field (docs/data-layout.md lists
each one with its fields). Writers and folds use :class:`EventName` instead of string
literals, so a misspelt name is an ``AttributeError`` where it is written, not an event
that silently never matches. Members are ``str``: ``EventName.trial_started ==
"trial_started"``, they hash alike and encode to the same JSON, so journals read from
disk (plain strings) compare equal and the on-disk format is unchanged.

Each event is also a frozen dataclass (:class:`TrialStarted`, :class:`GenerationTold`, …)
whose fields are the journal line's, as docs/data-layout.md lists them. The engine writes
events only as these (``Engine.emit(TrialStarted(step=…, …))``), so a misspelt or
forgotten field is a ``TypeError`` where the event is made. :func:`decode` turns a line
read from disk back into its dataclass and :meth:`JournalEvent.fields` gives the line's
fields again: ``decode(record).fields()`` is the record without its envelope (``seq``,
``event``, ``time``, ``crc``), for journals of this release and of 0.1.0 alike.
A field that only some lines of an event carry (the optimisation fields of a trial, the
``step`` of a pause), or that journals of earlier versions may lack, is :data:`ABSENT`
when a line has none: absent from the line, which is not the same as ``null``. Only the
fields the package reads unconditionally (a trial's ``step`` and ``cost``, a generation's
``candidates``, ...) are required of a line read back.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Mapping
from enum import Enum, StrEnum
from typing import Any, ClassVar, Final, dataclass_transform


class EventName(StrEnum):
    """The ``event`` of a journal line (docs/data-layout.md, "journal.jsonl")."""

    #: A process starts running a day.
    session_started = "session_started"
    #: The CAN host loop's own process was refused real-time scheduling (once a session).
    realtime_refused = "realtime_refused"
    #: Resumed with ``accept_config_change=true`` despite drift.
    config_change_accepted = "config_change_accepted"
    #: ``optimizer.state`` did not match the journal; the optimiser was rebuilt from it.
    optimizer_state_rejected = "optimizer_state_rejected"
    #: ``lsl.enabled=true``: the session's LSL streams and the LSL clock beside wall time.
    lsl_clock_mapped = "lsl_clock_mapped"
    #: The first session of a day: its steps in order.
    day_planned = "day_planned"
    #: The optimiser proposed a generation, before any of it is evaluated.
    generation_asked = "generation_asked"
    #: A trial starts.
    trial_started = "trial_started"
    #: A trial ended and was scored.
    trial_completed = "trial_completed"
    #: A trial was cut short (stop, fault, or found unfinished on resume).
    trial_aborted = "trial_aborted"
    #: The operator rejected a trial at review; it is re-run with the same candidate.
    trial_rejected = "trial_rejected"
    #: The operator paused (device in safe state).
    session_paused = "session_paused"
    #: The operator resumed after a pause.
    session_resumed = "session_resumed"
    #: Every candidate of a generation is scored and told to the optimiser.
    generation_told = "generation_told"
    #: A break starts.
    break_started = "break_started"
    #: A break was cut short by a stop.
    break_interrupted = "break_interrupted"
    #: A break ended.
    break_completed = "break_completed"
    #: Every step of the day is done.
    day_completed = "day_completed"
    #: Ctrl-C, SIGTERM, a device fault or a storage error stopped the session safely.
    session_interrupted = "session_interrupted"
    #: A session finished its day.
    session_ended = "session_ended"
    #: An observer (console, feedback page, recorder) raised and was detached.
    observer_failed = "observer_failed"


class Absent(Enum):
    """The type of :data:`ABSENT`: a field the journal line does not carry."""

    ABSENT = "absent"

    def __repr__(self) -> str:
        return "ABSENT"


#: A field that this line of its event does not carry (omitted from the line).
ABSENT: Final = Absent.ABSENT

#: The journal's own keys around an event's fields (storage/journal.py writes them).
ENVELOPE: Final = frozenset({"seq", "event", "time", "crc"})


class JournalEventError(ValueError):
    """A journal line that is not a well-formed event of this release."""


#: Event name → its dataclass; filled by :class:`JournalEvent`'s subclasses.
EVENT_TYPES: dict[EventName, type[JournalEvent]] = {}


@dataclass_transform(kw_only_default=True, frozen_default=True)
class JournalEvent:
    """One journal event's fields (a subclass per :class:`EventName`).

    A subclass declares its fields as annotations, as a frozen, keyword-only dataclass
    would (type checkers treat it as one: ``dataclass_transform``); this base builds
    the constructor, equality and ``repr`` itself, since ``@dataclass`` costs ~1.3 ms a
    class at import (≈ 30 ms of every start-up for the events of the journal).
    """

    #: The event this class is (a subclass sets it).
    kind: ClassVar[EventName]
    #: Its field names in declared order, those without a default, and the defaults.
    field_names: ClassVar[tuple[str, ...]] = ()
    required: ClassVar[frozenset[str]] = frozenset()
    _defaults: ClassVar[dict[str, Any]] = {}
    #: Fields of a line read from disk that this release does not know (written by a
    #: newer one): kept, so the line's fields come back whole.
    extra: Mapping[str, Any]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.kind in EVENT_TYPES:
            raise TypeError(f"{cls.kind} has two event classes: "
                            f"{EVENT_TYPES[cls.kind].__name__} and {cls.__name__}")
        names = [n for n, a in inspect.get_annotations(cls).items()
                 if not str(a).startswith(("ClassVar", "typing.ClassVar"))]
        cls.field_names = tuple(names)
        cls._defaults = {n: cls.__dict__[n] for n in names if n in cls.__dict__}
        cls.required = frozenset(n for n in names if n not in cls._defaults)
        EVENT_TYPES[cls.kind] = cls

    def __init__(self, *, extra: Mapping[str, Any] | None = None, **fields: Any) -> None:
        cls = type(self)
        unknown = [k for k in fields if k not in cls._defaults and k not in cls.required]
        if unknown:
            raise TypeError(f"{cls.__name__}() got an unexpected keyword argument "
                            f"{', '.join(map(repr, unknown))}")
        missing = [k for k in cls.field_names if k in cls.required and k not in fields]
        if missing:
            raise TypeError(f"{cls.__name__}() missing required keyword argument "
                            f"{', '.join(map(repr, missing))}")
        values = {**cls._defaults, **fields}
        for name in cls.field_names:
            object.__setattr__(self, name, values[name])
        object.__setattr__(self, "extra", dict(extra or {}))

    def __setattr__(self, name: str, value: Any) -> None:
        raise dataclasses.FrozenInstanceError(f"cannot assign to field {name!r}")

    def __delattr__(self, name: str) -> None:
        raise dataclasses.FrozenInstanceError(f"cannot delete field {name!r}")

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(getattr(self, n) == getattr(other, n) for n in (*self.field_names, "extra"))

    __hash__ = None  # type: ignore[assignment]  # fields hold lists and dicts

    def __repr__(self) -> str:
        shown = ", ".join(f"{n}={getattr(self, n)!r}" for n in self.field_names)
        return f"{type(self).__name__}({shown})"

    def fields(self) -> dict[str, Any]:
        """The journal line's fields (no envelope): every field but the :data:`ABSENT`
        ones, then :attr:`extra`."""
        out = {n: getattr(self, n) for n in self.field_names}
        return {**{k: v for k, v in out.items() if v is not ABSENT}, **self.extra}


def decode(record: Mapping[str, Any]) -> JournalEvent:
    """The dataclass of a journal line (a dict as :func:`read_journal` returns it).

    Raises :class:`JournalEventError` naming the event and what is wrong: an ``event``
    this release does not know, or a field its lines always carry that is missing.
    """
    name = record.get("event")
    try:
        cls = EVENT_TYPES[EventName(str(name))]
    except ValueError:
        raise JournalEventError(f"unknown event {name!r}") from None
    fields = {k: v for k, v in record.items() if k not in ENVELOPE}
    missing = [k for k in cls.field_names if k in cls.required and k not in fields]
    if missing:
        raise JournalEventError(f"{name} without {', '.join(missing)}")
    known = set(cls.field_names)
    return cls(**{k: v for k, v in fields.items() if k in known},
               extra={k: v for k, v in fields.items() if k not in known})


# -- the events, in the order docs/data-layout.md lists them ---------------------------
class SessionStarted(JournalEvent):
    """A process starts running a day."""

    kind = EventName.session_started
    day: int
    resumed: bool | Absent = ABSENT
    pid: int | Absent = ABSENT
    host: str | Absent = ABSENT
    version: str | Absent = ABSENT
    #: The config copy, relative to the participant's folder.
    config_file: str | Absent = ABSENT
    #: Every config value that changes the optimisation, flat.
    settings: dict[str, Any] | Absent = ABSENT
    #: The dead holder of the lock taken over.
    stale_lock: dict[str, Any] | Absent | None = ABSENT
    message: str | Absent = ABSENT
    #: A CSV reference path; null for a Fourier path (absent: journals before pinning).
    path_file: dict[str, Any] | Absent | None = ABSENT


class RealtimeRefused(JournalEvent):
    """The CAN host loop's own process was refused real-time scheduling."""

    kind = EventName.realtime_refused
    reason: str
    asked: str | Absent = ABSENT  # e.g. "SCHED_FIFO 80"
    memory_locked: bool | Absent | None = ABSENT
    pid: int | Absent | None = ABSENT  # the loop's process


class LslClockMapped(JournalEvent):
    """LSL's clock and the wall clock read together."""

    kind = EventName.lsl_clock_mapped
    day: int
    lsl_clock: float
    wall_time: float
    uncertainty_s: float | Absent = ABSENT
    streams: list[dict[str, Any]] | Absent = ABSENT
    liblsl: Any = ABSENT


class ConfigChangeAccepted(JournalEvent):
    """Resumed with ``accept_config_change=true`` despite drift."""

    kind = EventName.config_change_accepted
    changes: list[str]  # "key: old → new"


class OptimizerStateRejected(JournalEvent):
    """``optimizer.state`` did not match the journal; rebuilt from the journal."""

    kind = EventName.optimizer_state_rejected
    reason: str


class DayPlanned(JournalEvent):
    """The first session of a day: its steps in order."""

    kind = EventName.day_planned
    day: int
    steps: list[str]
    validation_order: list[list[str]] | Absent = ABSENT
    duration_s: float | Absent = ABSENT


class GenerationAsked(JournalEvent):
    """The optimiser proposed a generation, before any of it is evaluated."""

    kind = EventName.generation_asked
    generation: int
    candidates: list[dict[str, Any]]  # [{index, sampled, applied}]


class TrialStarted(JournalEvent):
    """A trial starts: an optimisation trial carries ``generation``, ``bout``,
    ``candidate``, ``sampled``; any other ``condition`` and ``round``."""

    kind = EventName.trial_started
    step: str
    day: int
    phase: str | Absent = ABSENT
    attempt: int | Absent = ABSENT
    stiffness: list[list[float]] | Absent = ABSENT  # both legs, Nm/rad
    generation: int | Absent = ABSENT
    bout: int | Absent = ABSENT
    candidate: int | Absent = ABSENT
    sampled: list[float] | Absent = ABSENT
    condition: str | Absent = ABSENT
    round: int | Absent | None = ABSENT


class TrialCompleted(JournalEvent):
    """A trial ended and was scored (the identity fields as :class:`TrialStarted`)."""

    kind = EventName.trial_completed
    step: str
    day: int
    phase: str
    attempt: int | Absent = ABSENT
    status: str | Absent = ABSENT
    trained_stiffness: list[float]  # [hip, knee], Nm/rad
    stiffness: list[list[float]] | Absent = ABSENT
    damping: list[list[float]] | Absent = ABSENT
    cost: dict[str, float]  # total, effort, tracking, stiffness
    n_samples: int | Absent = ABSENT
    discard_s: float | Absent = ABSENT
    diagnostics: dict[str, Any] | Absent = ABSENT
    device_state: Any = ABSENT
    generation: int | Absent = ABSENT
    bout: int | Absent = ABSENT
    candidate: int | Absent = ABSENT
    sampled: list[float] | Absent = ABSENT
    condition: str | Absent = ABSENT
    round: int | Absent | None = ABSENT


class TrialAborted(JournalEvent):
    """A trial was cut short; after a device fault with its samples' count and the
    driver's diagnostics."""

    kind = EventName.trial_aborted
    step: str
    day: int
    attempt: int | Absent = ABSENT
    reason: str | Absent = ABSENT
    n_samples: int | Absent = ABSENT
    diagnostics: dict[str, Any] | Absent = ABSENT


class TrialRejected(JournalEvent):
    """The operator rejected a trial at review; it is re-run with the same candidate."""

    kind = EventName.trial_rejected
    step: str
    day: int
    attempt: int
    reason: str | Absent = ABSENT


class SessionPaused(JournalEvent):
    """The operator paused (device in safe state); ``step``: the step it holds before."""

    kind = EventName.session_paused
    day: int | Absent = ABSENT
    step: str | Absent = ABSENT


class SessionResumed(JournalEvent):
    """The operator resumed after a pause."""

    kind = EventName.session_resumed
    day: int | Absent = ABSENT
    step: str | Absent = ABSENT


class GenerationTold(JournalEvent):
    """Every candidate of a generation is scored and told to the optimiser."""

    kind = EventName.generation_told
    generation: int
    costs: list[float]  # in candidate order
    mean: list[float]
    sigma: float
    covariance: list[list[float]]  # σ²C
    #: What ``last_mean`` validates (journals before it was journaled: the mean).
    recommended: list[float] | Absent = ABSENT
    status: dict[str, Any] | Absent = ABSENT  # Optimizer.status()


class BreakStarted(JournalEvent):
    """A break starts."""

    kind = EventName.break_started
    step: str
    day: int
    duration_s: float | Absent = ABSENT
    started_at: float  # epoch seconds


class BreakInterrupted(JournalEvent):
    """A break was cut short by a stop."""

    kind = EventName.break_interrupted
    step: str
    day: int
    reason: str | Absent = ABSENT
    at: str | Absent = ABSENT  # local time, ISO 8601


class BreakCompleted(JournalEvent):
    """A break ended."""

    kind = EventName.break_completed
    step: str
    day: int
    duration_s: float | Absent = ABSENT
    rested_s: float | Absent = ABSENT
    skipped: bool | Absent = ABSENT
    device_state: Any = ABSENT


class DayCompleted(JournalEvent):
    """Every step of the day is done."""

    kind = EventName.day_completed
    day: int
    best: dict[str, Any] | Absent | None = ABSENT  # {step, stiffness, cost}
    last_mean: list[float] | Absent | None = ABSENT
    device_state: Any = ABSENT


class SessionInterrupted(JournalEvent):
    """A stop, a device fault, a storage error or a bug stopped the session safely."""

    kind = EventName.session_interrupted
    day: int
    reason: str | Absent = ABSENT
    traceback_file: str | Absent | None = ABSENT  # after an internal error


class SessionEnded(JournalEvent):
    """A session finished its day."""

    kind = EventName.session_ended
    day: int
    status: str | Absent = ABSENT


class ObserverFailed(JournalEvent):
    """An observer raised and was detached (the recorder: the session stopped)."""

    kind = EventName.observer_failed
    day: int | Absent = ABSENT
    observer: str
    hook: str | Absent = ABSENT  # on_event or on_samples
    error: str | Absent = ABSENT  # the exception's type
    message: str | Absent = ABSENT
    critical: bool | Absent = ABSENT
    step: str | Absent = ABSENT  # on_samples: the trial whose samples it was given
