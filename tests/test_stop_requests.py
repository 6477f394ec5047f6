"""A stop is never lost: a signal's raise that lands where Python drops or wraps it.

The session's SIGINT/SIGTERM handler raises :class:`SessionInterrupted` wherever the main
thread is. Found by SIGTERM-ing real-time sessions over and over: one landed while numba
was being imported in the first trial, was wrapped in a ``RuntimeError`` (``__set_name__``)
and came out as a *device fault* (exit 3); one landing in a finaliser is printed and
dropped, and the session would run on. These tests put the real handler's raise in those
places, deterministically, through a display's ``on_samples`` and through the driver.
"""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from typing import Any

import pytest

from hilo_protocol import drivers
from hilo_protocol.core_types import SampleBlock
from hilo_protocol.engine.session import run_session
from hilo_protocol.errors import (
    EXIT_INTERRUPTED,
    SessionInterrupted,
    interruption_in,
    raise_pending_stop,
    request_stop,
    stop_handled,
)
from hilo_protocol.storage.journal import Event, read_journal
from tests.fakes import FakeExoskeleton
from tests.test_engine import app_for


@pytest.fixture(autouse=True)
def fake_driver(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(drivers.BUILTIN_DRIVERS, "fake", "tests.fakes:FakeExoskeleton")


def sigterm_now() -> None:
    """What a SIGTERM does here and now: the session's own handler runs."""
    handler = signal.getsignal(signal.SIGTERM)
    assert callable(handler)
    handler(signal.SIGTERM, None)


class _Finalised:
    def __del__(self) -> None:  # a finaliser: Python prints what it raises and drops it
        sigterm_now()


class _Descriptor:
    def __set_name__(self, owner: type, name: str) -> None:  # as in a class body an
        sigterm_now()  # import runs: Python 3.11 wraps it (RuntimeError from it)


def sigterm_in(where: str) -> None:
    if where == "a finaliser":
        _Finalised()
    elif where == "an import":
        type("CFGraph", (), {"_exit_points": _Descriptor()})
    else:
        raise AssertionError(where)


class StopsOnce:
    """A display: on its ``n``-th block, SIGTERM arrives in ``where``."""

    observer_name = "display"

    def __init__(self, where: str, n: int = 3) -> None:
        self.where, self.n, self.blocks = where, n, 0

    def on_event(self, event: Event) -> None:
        pass

    def on_samples(self, step: Any, block: SampleBlock) -> None:
        self.blocks += 1
        if self.blocks == self.n:
            sigterm_in(self.where)


def journal_of(data: Path) -> list[Event]:
    return read_journal(data / "quick" / "S1" / "journal.jsonl").events


def check_stopped_and_resumable(data: Path) -> None:
    events = journal_of(data)
    kinds = [e["event"] for e in events]
    assert events[-1]["event"] == "session_interrupted" and events[-1]["reason"] == "SIGTERM"
    assert "trial_aborted" in kinds  # the trial it came in is cut short, re-run on resume
    assert "observer_failed" not in kinds  # a stop is no display's failure
    faults = [e for e in events if e["event"] == "trial_aborted" and "driver_error"
              in str(e.get("reason", ""))]
    assert faults == []  # nor the device's
    assert run_session(app_for(data, "day=1", "record=false")) == 0


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("where", ["a finaliser", "an import"])
def test_a_sigterm_in_a_display_stops_the_session(tmp_path: Path, where: str) -> None:
    display = StopsOnce(where)
    code = run_session(app_for(tmp_path, "day=1", "record=false"), observers=[display])
    assert code == EXIT_INTERRUPTED
    assert display.blocks == display.n  # stopped at that block, not at the day's end
    check_stopped_and_resumable(tmp_path)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("where", ["a finaliser", "an import"])
def test_a_sigterm_in_the_drivers_trial_stops_the_session_and_is_no_fault(
        tmp_path: Path, where: str, monkeypatch: pytest.MonkeyPatch) -> None:
    trials = {"n": 0}
    run_trial = FakeExoskeleton._run_trial

    def stopping(self: FakeExoskeleton, command: Any, on_block: Any) -> Any:
        trials["n"] += 1
        if trials["n"] == 3:  # in the driver's own code, before it hands out a block
            sigterm_in(where)
        return run_trial(self, command, on_block)

    monkeypatch.setattr(FakeExoskeleton, "_run_trial", stopping)
    code = run_session(app_for(tmp_path, "day=1", "record=false"))
    assert code == EXIT_INTERRUPTED
    check_stopped_and_resumable(tmp_path)


def test_a_stop_is_found_however_deep_it_was_wrapped() -> None:
    stop = SessionInterrupted("SIGINT")
    try:
        try:
            raise stop
        except SessionInterrupted as inner:
            raise RuntimeError("while importing") from inner
    except RuntimeError as outer:
        try:
            raise ValueError("while handling it") from None
        except ValueError as during:
            during.__context__ = outer  # raised while the wrapper was being handled
            assert interruption_in(during) is stop
        assert interruption_in(outer) is stop
    assert interruption_in(KeyError("cost")) is None
    looped = ValueError("a")
    looped.__context__ = ValueError("b")
    looped.__context__.__context__ = looped  # a cycle ends the walk
    assert interruption_in(looped) is None


def test_a_pending_stop_is_raised_in_the_main_thread_until_handled() -> None:
    stop_handled()
    raise_pending_stop()  # none pending: nothing
    assert isinstance(request_stop("SIGTERM"), SessionInterrupted)
    raised: list[BaseException] = []

    def elsewhere() -> None:
        try:
            raise_pending_stop()
        except BaseException as exc:  # pragma: no cover - the failure it guards against
            raised.append(exc)

    worker = threading.Thread(target=elsewhere)
    worker.start()
    worker.join()
    assert raised == []  # another thread (the CAN loop, a display's) is never interrupted
    with pytest.raises(SessionInterrupted) as info:
        raise_pending_stop()
    assert info.value.signal_name == "SIGTERM"
    with pytest.raises(SessionInterrupted):
        raise_pending_stop()  # until the session acts on it
    stop_handled()
    raise_pending_stop()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("where", ["a finaliser", "an import"])
def test_a_sigterm_while_connecting_stops_before_anything_is_written(
        tmp_path: Path, where: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from hilo_protocol.engine import session as sessions

    connect = sessions._connect

    def connecting(*args: Any) -> Any:
        found = connect(*args)
        sigterm_in(where)
        return found

    monkeypatch.setattr(sessions, "_connect", connecting)
    assert run_session(app_for(tmp_path, "day=1", "record=false")) == EXIT_INTERRUPTED
    assert not (tmp_path / "quick" / "S1" / "journal.jsonl").exists()
    monkeypatch.setattr(sessions, "_connect", connect)
    assert run_session(app_for(tmp_path, "day=1", "record=false")) == 0
