"""Journal event names are declared once (storage/events.py), documented, and used as such.

The scan reads the package's source (AST): an event name written as a string literal
anywhere but in the events module is a second spelling that nothing checks. A journal
written by release 0.1.0 (before the names were typed) still resumes: the on-disk format
is unchanged.
"""

from __future__ import annotations

import ast
import re
import shutil
from pathlib import Path

import pytest

from hilo_protocol import drivers
from hilo_protocol.engine.session import run_session
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import read_journal
from tests.killing import check_study
from tests.test_engine import app_for

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "hilo_protocol"
EVENTS_MODULE = PACKAGE / "storage" / "events.py"
#: Modules that still spell event names as literals (none now; the test fails when one
#: listed here no longer does, so the list only shrinks).
NOT_YET_TYPED: set[str] = set()
#: A journal of release 0.1.0: day 1 of ``protocol=quick`` on the fake device, killed
#: (SIGKILL, ``HILO_CRASH_AT=trial.after_samples:10``) during bout 2, trial 2.
OLD_JOURNAL = Path(__file__).parent / "fixtures" / "journal-0.1.0-killed-in-day1.jsonl"


@pytest.fixture(autouse=True)
def fake_driver(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(drivers.BUILTIN_DRIVERS, "fake", "tests.fakes:FakeExoskeleton")


def documented_events() -> list[str]:
    """The event names of docs/data-layout.md's table of journal events."""
    text = (ROOT / "docs" / "data-layout.md").read_text()
    table = text.split("| event | written when | fields |", 1)[1].split("\n\n", 1)[0]
    return re.findall(r"^\| `([a-z_]+)` \|", table, flags=re.MULTILINE)


def literal_event_names(path: Path) -> list[tuple[int, str]]:
    """(line, name) of every string constant in ``path`` that is an event name."""
    names = {str(e) for e in EventName}
    tree = ast.parse(path.read_text(), str(path))
    return [(node.lineno, node.value) for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and node.value in names]


def test_every_event_is_declared_once_and_documented() -> None:
    documented = documented_events()
    assert len(documented) == len(set(documented))
    assert sorted(documented) == sorted(str(e) for e in EventName)
    assert all(e.name == e.value for e in EventName)


def test_no_event_name_is_spelt_as_a_literal_outside_the_events_module() -> None:
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        relative = str(path.relative_to(PACKAGE))
        if path == EVENTS_MODULE:
            continue
        literals = literal_event_names(path)
        if relative in NOT_YET_TYPED:
            assert literals, f"{relative} is typed now: remove it from NOT_YET_TYPED"
        elif literals:
            found[relative] = literals
    assert found == {}


def test_every_event_the_engine_writes_is_named_by_the_enum() -> None:
    """``emit`` and a journal's ``append`` are given ``EventName.<member>`` everywhere."""
    members = {e.name for e in EventName}
    written = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
                continue
            target = ast.unparse(node.func.value)
            if node.func.attr == "emit" or (node.func.attr == "append" and
                                            "journal" in target):
                first = node.args[0] if node.args else None
                written.append((path.name, node.lineno, ast.unparse(first) if first else ""))
    assert written  # the scan sees the writers
    checked = "EventName(event)"  # Engine.emit's own append: refuses an undeclared name
    bad = [w for w in written if w[2] != checked and not (
        w[2].startswith("EventName.") and w[2].split(".", 1)[1] in members)]
    assert bad == []


def test_an_undeclared_event_is_refused_before_it_is_journaled(tmp_path: Path) -> None:
    from hilo_protocol.engine.engine import Engine, EngineParts
    from hilo_protocol.storage.journal import Journal

    journal = Journal(tmp_path / "journal.jsonl")
    try:
        engine = Engine.__new__(Engine)  # emit needs only the journal and the observers
        engine.p = EngineParts.__new__(EngineParts)
        engine.p.journal = journal
        engine.observers = type("Nobody", (), {"event": staticmethod(lambda record: None)})()
        with pytest.raises(ValueError, match="trial_complete"):
            engine.emit("trial_complete", step="d1/bout1/trial1")  # type: ignore[arg-type]
        assert journal.events == []
        record = engine.emit(EventName.trial_started, step="d1/bout1/trial1")
        assert type(record["event"]) is str and record == read_journal(journal.path).events[0]
    finally:
        journal.close()


def test_a_journal_of_release_0_1_0_resumes_as_an_uninterrupted_run(tmp_path: Path) -> None:
    assert run_session(app_for(tmp_path / "ref", "day=1", "record=false")) == 0
    reference = (tmp_path / "ref" / "quick" / "S1" / "trials.csv").read_bytes()
    folder = tmp_path / "run" / "quick" / "S1"
    folder.mkdir(parents=True)
    shutil.copyfile(OLD_JOURNAL, folder / "journal.jsonl")  # no optimizer.state, no trials.csv
    old = OLD_JOURNAL.read_bytes()
    assert run_session(app_for(tmp_path / "run", "day=1", "record=false")) == 0
    assert (folder / "journal.jsonl").read_bytes().startswith(old)  # appended to, unchanged
    check_study(folder, reference)
    events = read_journal(folder / "journal.jsonl").events
    resumed = [e for e in events if e["event"] == EventName.trial_aborted]
    assert [e["step"] for e in resumed] == ["d1/bout2/trial2"]
