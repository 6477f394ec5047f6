"""Every journal event name, declared once.

The journal's lines name their event in the ``event`` field (docs/data-layout.md lists
each one with its fields). Writers and folds use :class:`EventName` instead of string
literals, so a misspelt name is an ``AttributeError`` where it is written, not an event
that silently never matches. Members are ``str``: ``EventName.trial_started ==
"trial_started"``, they hash alike and encode to the same JSON, so journals read from
disk (plain strings) compare equal and the on-disk format is unchanged.
"""

from __future__ import annotations

from enum import StrEnum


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

