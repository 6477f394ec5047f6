"""The session's observers, each isolated from the session and from the others.

An observer (the console, the feedback page, the recorder, ...) is told every journaled
event and every block of samples. A bug in a display must not become a device fault nor
stop a study: an observer that raises is logged once with its traceback, detached (it is
told nothing more), and its failure is journaled as ``observer_failed`` naming it; the
trial and the session go on.

The recorder is *critical*: the raw data of every trial is part of the study, so its
failure stops the session safely instead — a full disk is the
:class:`~hilo_protocol.errors.StorageError` it raises, any other failure is turned into
one naming its file, and the session ends with the storage exit code, nothing journaled
lost, resumable (docs/data-layout.md, "When the data folder cannot be written").
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Protocol

from hilo_protocol.core_types import SampleBlock
from hilo_protocol.day_plan import Step
from hilo_protocol.errors import StorageError, interruption_in
from hilo_protocol.storage.journal import Event

log = logging.getLogger(__name__)


class Observer(Protocol):
    """Something that watches a session: a console, a recorder, a feedback display.

    An observer may name itself with an ``observer_name`` attribute (in the lab's words,
    e.g. ``"plain console"``); otherwise its class name is used.
    """

    def on_event(self, event: Event) -> None:
        """A journaled event (already durable)."""

    def on_samples(self, step: Step, block: SampleBlock) -> None:
        """A block of samples of the trial that is running."""


@dataclass(frozen=True, eq=False)  # one per observer, compared by identity
class Subscriber:
    """An observer with the name its failures are journaled under, and whether it is
    critical (its failure stops the session as a storage error instead of detaching it)."""

    observer: Observer
    name: str
    critical: bool = False

    @classmethod
    def of(cls, observer: Observer | Subscriber) -> Subscriber:
        """``observer`` as a (non-critical) subscriber named after itself."""
        if isinstance(observer, Subscriber):
            return observer
        name = getattr(observer, "observer_name", None) or type(observer).__name__
        return cls(observer, str(name))


@dataclass(frozen=True)
class ObserverFailure:
    """One observer's failure, as journaled in ``observer_failed``."""

    observer: str
    hook: str  # "on_event" or "on_samples"
    error: str  # the exception's type, e.g. "KeyError"
    message: str
    critical: bool
    step: str | None = None  # the trial whose samples it was given, for on_samples

    def fields(self) -> dict[str, Any]:
        """The fields of the ``observer_failed`` event."""
        where = {} if self.step is None else {"step": self.step}
        return {"observer": self.observer, "hook": self.hook, "error": self.error,
                "message": self.message, "critical": self.critical, **where}


#: Journals a failure (the engine emits it as ``EventName.observer_failed``).
FailureSink = Callable[[ObserverFailure], None]


class Observers:
    """Tells every attached observer each event and block; isolates their failures.

    ``journal_failure`` journals an :class:`ObserverFailure`; it is called after every
    attached observer has been told, so the others see events in journal order.
    """

    def __init__(self, observers: Iterable[Observer | Subscriber],
                 journal_failure: FailureSink) -> None:
        self.attached: list[Subscriber] = [Subscriber.of(o) for o in observers]
        self.failures: list[ObserverFailure] = []
        self._journal_failure = journal_failure

    def event(self, event: Event) -> None:
        """Tell every attached observer a journaled event."""
        self._tell("on_event", None, lambda o: o.on_event(event))

    def samples(self, step: Step, block: SampleBlock) -> None:
        """Tell every attached observer a block of samples of ``step``."""
        self._tell("on_samples", step.id, lambda o: o.on_samples(step, block))

    def _tell(self, hook: str, step: str | None, call: Callable[[Observer], None]) -> None:
        storage: StorageError | None = None
        failed: list[tuple[Subscriber, ObserverFailure]] = []
        for sub in list(self.attached):
            try:
                call(sub.observer)
            except StorageError as error:
                if sub.critical:  # a full disk: the session stops as for any storage error
                    self._detach(sub)
                    storage = storage or error
                    continue
                failed.append((sub, self._failed(sub, hook, step, error)))
            except Exception as exc:
                stop = interruption_in(exc)
                if stop is not None:  # a stop that arrived in the observer, wrapped: no failure
                    raise stop from exc
                failed.append((sub, self._failed(sub, hook, step, exc)))
        for sub, failure in failed:
            self._journal_failure(failure)
            if sub.critical and storage is None:
                storage = _as_storage_error(sub, failure)
        if storage is not None:
            raise storage

    def _failed(self, sub: Subscriber, hook: str, step: str | None,
                exc: Exception) -> ObserverFailure:
        """Log the failure once with its traceback and detach the observer."""
        self._detach(sub)
        failure = ObserverFailure(sub.name, hook, type(exc).__name__, str(exc), sub.critical,
                                  step)
        consequence = ("the session stops safely" if sub.critical else
                       "it is detached and the session goes on without it")
        log.error("observer %s failed in %s (%s: %s); %s", sub.name, hook, failure.error,
                  failure.message, consequence, exc_info=exc)
        self.failures.append(failure)
        return failure

    def _detach(self, sub: Subscriber) -> None:
        if sub in self.attached:
            self.attached.remove(sub)


def _as_storage_error(sub: Subscriber, failure: ObserverFailure) -> StorageError:
    """A critical observer's failure other than a full disk, as the storage error it is:
    what it writes (the recording) can no longer be written."""
    where = getattr(sub.observer, "path", sub.name)
    return StorageError(where, f"the {sub.name} failed ({failure.error}: {failure.message}; "
                               "traceback in the log)")
