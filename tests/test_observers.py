"""A display bug is not a device fault: observers are isolated from the session.

An observer that raises is logged with its traceback, detached, journaled as
``observer_failed`` and the day completes (exit 0); the recorder is critical, so its
failure stops the session safely as a storage error (exit 4), resumable. In-process on the
fake device, and in real CLI processes on the simulator.
"""

from __future__ import annotations

import logging
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest

from hilo_protocol import drivers
from hilo_protocol.core_types import SampleBlock
from hilo_protocol.engine.observers import ObserverFailure, Observers, Subscriber
from hilo_protocol.engine.session import run_session
from hilo_protocol.errors import EXIT_STORAGE_ERROR, StorageError
from hilo_protocol.recording import Recorder, Recording
from hilo_protocol.storage.journal import Event, read_journal
from tests.conftest import CLI
from tests.killing import check_study
from tests.test_engine import app_for

#: Day 1 of a short study for S1 on the simulator (as tests/test_storage_faults.py).
DAY1 = ["+participant=S1", "day=1", "protocol=quick", "protocol.optimisation.trial_s=10",
        "protocol.optimisation.discard_s=2", "protocol.validation.trial_s=10",
        "protocol.final.trial_s=10", "console=plain"]


@pytest.fixture(autouse=True)
def fake_driver(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(drivers.BUILTIN_DRIVERS, "fake", "tests.fakes:FakeExoskeleton")


class Buggy:
    """A display with a bug: raises ``KeyError`` in ``hook`` the ``n``-th time it is called."""

    observer_name = "buggy display"

    def __init__(self, hook: str, n: int = 3) -> None:
        self.hook, self.n = hook, n
        self.calls = {"on_event": 0, "on_samples": 0}

    def _call(self, hook: str) -> None:
        self.calls[hook] += 1
        if hook == self.hook and self.calls[hook] >= self.n:
            raise KeyError("cost")

    def on_event(self, event: Event) -> None:
        self._call("on_event")

    def on_samples(self, step: Any, block: SampleBlock) -> None:
        self._call("on_samples")


class Watch:
    """A working display beside it: every event it was told."""

    def __init__(self) -> None:
        self.events: list[Event] = []
        self.blocks = 0

    def on_event(self, event: Event) -> None:
        self.events.append(event)

    def on_samples(self, step: Any, block: SampleBlock) -> None:
        self.blocks += 1


def journal_of(data: Path) -> list[Event]:
    return read_journal(data / "quick" / "S1" / "journal.jsonl").events


@pytest.mark.parametrize("hook", ["on_samples", "on_event"])
def test_an_observer_that_raises_is_detached_and_the_day_completes(
        tmp_path: Path, hook: str, caplog: pytest.LogCaptureFixture) -> None:
    buggy, watch = Buggy(hook), Watch()
    with caplog.at_level(logging.ERROR, logger="hilo_protocol"):
        code = run_session(app_for(tmp_path, "day=1", "record=false"),
                           observers=[buggy, watch])
    assert code == 0
    events = journal_of(tmp_path)
    kinds = [e["event"] for e in events]
    assert kinds[-2:] == ["day_completed", "session_ended"]
    assert "trial_aborted" not in kinds and "session_interrupted" not in kinds
    failed = [e for e in events if e["event"] == "observer_failed"]
    assert len(failed) == 1
    assert {k: failed[0][k] for k in ("observer", "hook", "error", "message", "critical")} == {
        "observer": "buggy display", "hook": hook, "error": "KeyError", "message": "'cost'",
        "critical": False}
    assert ("step" in failed[0]) == (hook == "on_samples")
    assert buggy.calls[hook] == buggy.n  # detached after its failure: told nothing more
    assert watch.events == events  # the others were told everything, in journal order
    logged = [r for r in caplog.records if "buggy display" in r.getMessage()]
    assert len(logged) == 1 and logged[0].exc_info is not None  # once, with its traceback


def test_the_session_is_as_without_the_broken_observer(tmp_path: Path) -> None:
    assert run_session(app_for(tmp_path / "ref", "day=1", "record=false")) == 0
    assert run_session(app_for(tmp_path / "run", "day=1", "record=false"),
                       observers=[Buggy("on_samples", n=1)]) == 0
    reference = (tmp_path / "ref" / "quick" / "S1" / "trials.csv").read_bytes()
    check_study(tmp_path / "run" / "quick" / "S1", reference)


def test_observers_failing_together_are_each_journaled_once() -> None:
    journaled: list[ObserverFailure] = []
    first, second, watch = Buggy("on_event", n=1), Buggy("on_event", n=1), Watch()
    observers = Observers([first, Subscriber(second, "second display"), watch],
                          journaled.append)
    observers.event({"event": "trial_started"})
    observers.event({"event": "trial_completed"})
    assert [(f.observer, f.hook) for f in journaled] == [("buggy display", "on_event"),
                                                         ("second display", "on_event")]
    assert [o.observer for o in observers.attached] == [watch]
    assert [e["event"] for e in watch.events] == ["trial_started", "trial_completed"]


def test_a_critical_observer_stops_the_session_as_a_storage_error() -> None:
    journaled: list[ObserverFailure] = []
    watch = Watch()
    observers = Observers([Subscriber(Buggy("on_event", n=1), "recorder", critical=True),
                           watch], journaled.append)
    with pytest.raises(StorageError, match=r"the recorder failed \(KeyError: 'cost'"):
        observers.event({"event": "trial_started"})
    assert watch.events == [{"event": "trial_started"}]  # told before the stop
    assert [(f.observer, f.critical) for f in journaled] == [("recorder", True)]


def test_a_recorder_bug_stops_safely_with_the_storage_exit_code_and_resumes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert run_session(app_for(tmp_path / "ref", "day=1", "record=false")) == 0
    reference = (tmp_path / "ref" / "quick" / "S1" / "trials.csv").read_bytes()
    real = Recorder.on_samples
    calls = {"n": 0}

    def broken(self: Recorder, step: Any, block: SampleBlock) -> None:
        calls["n"] += 1
        if calls["n"] == 5:
            raise ValueError("a bug in the recorder")
        real(self, step, block)

    monkeypatch.setattr(Recorder, "on_samples", broken)
    data = tmp_path / "run"
    assert run_session(app_for(data, "day=1")) == EXIT_STORAGE_ERROR
    events = journal_of(data)
    kinds = [e["event"] for e in events]
    assert kinds[-3:] == ["observer_failed", "trial_aborted", "session_interrupted"]
    assert events[-3]["observer"] == "recorder" and events[-3]["critical"] is True
    assert all(e["reason"].startswith("storage: cannot write ") and "recorder failed" in
               e["reason"] for e in events[-2:])
    assert "driver_error" not in (data / "quick" / "S1" / "journal.jsonl").read_text()

    monkeypatch.setattr(Recorder, "on_samples", real)
    assert run_session(app_for(data, "day=1")) == 0
    check_study(data / "quick" / "S1", reference)
    first, second = sorted((data / "quick" / "S1" / "recordings").glob("*.mcap"))
    assert Recording(first).complete and Recording(second).complete  # closed on the way out


# -- real processes ---------------------------------------------------------------------------
#: Runs the CLI with the plain console broken in one hook (argv: hook, then the overrides).
BROKEN_CONSOLE = textwrap.dedent("""
    import sys
    from hilo_protocol.console_plain import PlainConsole

    hook = sys.argv.pop(1)
    calls = []

    def broken(self, *args):
        calls.append(1)
        if len(calls) == 3:
            raise KeyError("cost")

    setattr(PlainConsole, hook, broken)
    from hilo_protocol.cli import main
    main()
""")


@pytest.mark.parametrize("hook", ["on_samples", "on_event"])
def test_a_broken_console_in_a_real_process_is_not_a_device_fault(cli: CLI, hook: str) -> None:
    done = subprocess.run([sys.executable, "-c", BROKEN_CONSOLE, hook, *DAY1],
                          cwd=cli.cwd, env=cli.env(), capture_output=True, text=True,
                          timeout=300, check=False)
    assert done.returncode == 0, done.stderr
    assert "device fault" not in done.stderr.lower()
    assert done.stderr.count("Traceback") == 1 and "KeyError: 'cost'" in done.stderr
    assert f"observer plain console failed in {hook}" in done.stderr
    folder = cli.participant("S1", "quick")
    events = read_journal(folder / "journal.jsonl").events
    kinds = [e["event"] for e in events]
    assert kinds.count("observer_failed") == 1 and kinds[-1] == "session_ended"
    assert "trial_aborted" not in kinds
    failed = next(e for e in events if e["event"] == "observer_failed")
    assert (failed["observer"], failed["hook"], failed["error"]) == ("plain console", hook,
                                                                     "KeyError")
    recording = next((folder / "recordings").glob("*.mcap"))
    assert Recording(recording).complete  # the recorder went on beside it


def test_a_feedback_ticker_that_fails_is_journaled_and_the_day_completes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The page's frames are built on the feedback server's ticker thread: its failure
    reaches the journal as ``observer_failed`` (from the engine's thread, at the page's
    next event), once; the page is detached and the day completes."""
    from hilo_protocol.web import FeedbackState, feedback_for

    def broken(self: FeedbackState, now: float | None = None) -> dict[str, Any]:
        raise ZeroDivisionError("the score of nothing")

    monkeypatch.setattr(FeedbackState, "frame", broken)
    app = app_for(tmp_path, "day=1", "record=false", "feedback.enabled=true",
                  "feedback.port=0")
    with feedback_for(app) as observers:
        deadline = time.monotonic() + 60  # the ticker's first frame comes at once
        while observers[0]._ticker_failure is None:  # type: ignore[attr-defined]
            assert time.monotonic() < deadline
            time.sleep(0.01)
        code = run_session(app, observers=observers)
    assert code == 0
    events = journal_of(tmp_path)
    failed = [e for e in events if e["event"] == "observer_failed"]
    assert len(failed) == 1, failed
    assert failed[0]["observer"] == "feedback page" and failed[0]["error"] == "TickerFailed"
    assert "ZeroDivisionError: the score of nothing" in failed[0]["message"]
    assert not failed[0]["critical"]
    assert [e["event"] for e in events][-2:] == ["day_completed", "session_ended"]
