"""Journal event names are declared once (storage/events.py), documented, and used as such.

The scan reads the package's source (AST): an event name written as a string literal
anywhere but in the events module is a second spelling that nothing checks. A journal
written by release 0.1.0 (before the names were typed) still resumes: the on-disk format
is unchanged.
"""

from __future__ import annotations

import ast
import dataclasses
import re
import shutil
from pathlib import Path

import pytest

from hilo_protocol import drivers
from hilo_protocol.engine.session import run_session
from hilo_protocol.storage.events import (
    ENVELOPE,
    EVENT_TYPES,
    EventName,
    JournalEventError,
    SessionEnded,
    SessionPaused,
    TrialAborted,
    TrialStarted,
    decode,
)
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


def test_every_event_the_package_writes_is_a_typed_event() -> None:
    """``emit`` and ``append_event`` are given ``ev.<EventClass>(…)`` everywhere (or a
    driver's typed notice), and nothing appends a name and loose fields to a journal."""
    classes = {cls.__name__ for cls in EVENT_TYPES.values()}
    written, loose = [], []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
                continue
            target = ast.unparse(node.func.value)
            if node.func.attr in ("emit", "append_event"):
                first = node.args[0] if node.args else None
                written.append((path.name, node.lineno, ast.unparse(first) if first else ""))
            elif node.func.attr == "append" and "journal" in target:
                loose.append((path.name, node.lineno))
    assert len(written) > 25  # the scan sees the writers
    passed_on = {"event", "notice"}  # Engine.emit → append_event; a driver's notice
    bad = [w for w in written if w[2] not in passed_on and not (
        w[2].startswith("ev.") and w[2][3:].split("(", 1)[0] in classes)]
    assert bad == [] and loose == []


def test_a_misspelt_or_missing_field_is_refused_where_the_event_is_made() -> None:
    fields = {"step": "d1/bout1/trial1", "day": 1, "attempt": 1, "reason": "stop"}
    assert TrialAborted(**fields).fields() == fields  # ABSENT fields are left out
    with pytest.raises(TypeError, match="resaon"):
        TrialAborted(step="d1/bout1/trial1", day=1, attempt=1, resaon="stop")  # type: ignore[call-arg]
    with pytest.raises(TypeError, match="'step'"):
        TrialAborted(day=1, attempt=1, reason="stop")  # type: ignore[call-arg]
    with pytest.raises(dataclasses.FrozenInstanceError):
        TrialAborted(**fields).reason = "other"  # type: ignore[misc]
    assert TrialAborted(**fields) == TrialAborted(**fields) != TrialAborted(**{
        **fields, "attempt": 2})
    assert TrialAborted(**fields) != SessionPaused(day=1)
    assert repr(SessionPaused(day=1)) == "SessionPaused(day=1, step=ABSENT)"
    assert TrialStarted.required == {"step", "day"}  # what the package reads of every line
    assert TrialAborted(step="d1/bout1/trial1", day=1).fields() == {
        "step": "d1/bout1/trial1", "day": 1}


def test_an_event_is_journaled_as_the_line_it_decodes_from(tmp_path: Path) -> None:
    from hilo_protocol.engine.engine import Engine, EngineParts
    from hilo_protocol.storage.journal import Journal

    journal = Journal(tmp_path / "journal.jsonl")
    try:
        engine = Engine.__new__(Engine)  # emit needs only the journal and the observers
        engine.p = EngineParts.__new__(EngineParts)
        engine.p.journal = journal
        engine.observers = type("Nobody", (), {"event": staticmethod(lambda record: None)})()
        paused = SessionPaused(day=1)
        record = engine.emit(paused)
        assert record == read_journal(journal.path).events[0]
        assert type(record["event"]) is str and record["event"] == "session_paused"
        assert "step" not in record  # absent, not null
        assert decode(record) == paused
    finally:
        journal.close()


def test_decode_names_what_is_wrong_and_keeps_what_a_newer_release_added() -> None:
    with pytest.raises(JournalEventError, match="unknown event 'trial_complete'"):
        decode({"seq": 1, "event": "trial_complete", "step": "d1/bout1/trial1"})
    with pytest.raises(JournalEventError, match="session_ended without day"):
        decode({"seq": 1, "event": "session_ended", "status": "day_completed"})
    newer = {"seq": 3, "event": "session_ended", "time": "t", "day": 2, "status": "x",
             "weather": "rain"}
    event = decode(newer)
    assert event == SessionEnded(day=2, status="x", extra={"weather": "rain"})
    assert event.fields() == {"day": 2, "status": "x", "weather": "rain"}


@pytest.mark.parametrize("source", ["release 0.1.0", "this release"])
def test_every_line_of_a_journal_decodes_and_encodes_back(tmp_path: Path, source: str) -> None:
    """The 0.1.0 fixture (killed during a trial) and a whole day of ``protocol=quick``
    written now: each line's dataclass gives the line's fields back."""
    if source == "release 0.1.0":
        events = read_journal(OLD_JOURNAL).events
    else:
        assert run_session(app_for(tmp_path, "day=1", "record=false")) == 0
        events = read_journal(tmp_path / "quick" / "S1" / "journal.jsonl").events
    kinds = set()
    for record in events:
        event = decode(record)
        kinds.add(event.kind)
        assert type(event) is EVENT_TYPES[EventName(record["event"])]
        assert event.extra == {}
        assert event.fields() == {k: v for k, v in record.items() if k not in ENVELOPE}
    assert {EventName.trial_started, EventName.trial_completed, EventName.generation_told,
            EventName.break_completed} <= kinds


def test_every_event_class_has_the_fields_the_docs_list() -> None:
    text = (ROOT / "docs" / "data-layout.md").read_text()
    table = text.split("| event | written when | fields |", 1)[1].split("\n\n", 1)[0]
    rows = {m.group(1): m.group(2) for m in
            re.finditer(r"^\| `([a-z_]+)` \|[^|]*\|(.*)\|$", table, flags=re.MULTILINE)}
    started = set(TrialStarted.field_names)
    for kind, cls in EVENT_TYPES.items():
        documented = set(re.findall(r"`([a-z_0-9]+)`", rows[str(kind)]))
        if kind == EventName.trial_completed:  # "the trial_started fields, …"
            documented |= started
        names = set(cls.field_names)
        assert names <= documented, (kind, names - documented)


def test_a_journal_line_this_release_cannot_read_is_refused_naming_the_line(
        tmp_path: Path) -> None:
    from hilo_protocol.engine.session import prepare
    from hilo_protocol.storage.journal import JournalCorrupt, encode_event

    folder = tmp_path / "quick" / "S1"
    folder.mkdir(parents=True)
    lines = OLD_JOURNAL.read_bytes().splitlines(keepends=True)
    damaged = read_journal(OLD_JOURNAL).events[2]  # a trial_started: drop its step
    assert damaged["event"] == EventName.trial_started
    del damaged["step"]
    lines[2] = encode_event(damaged)  # a valid checksum: only the event is wrong
    (folder / "journal.jsonl").write_bytes(b"".join(lines))
    before = (folder / "journal.jsonl").read_bytes()
    with pytest.raises(JournalCorrupt, match=r"line 3: trial_started without step"):
        prepare(app_for(tmp_path, "day=1", "record=false"))
    assert (folder / "journal.jsonl").read_bytes() == before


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


def test_a_line_with_only_the_fields_the_package_reads_still_decodes() -> None:
    """Earlier versions wrote fewer fields (no ``path_file``, no ``recommended``, ...):
    every optional field of every line of the 0.1.0 fixture may be missing, and the
    line still decodes, the missing fields ABSENT."""
    for record in read_journal(OLD_JOURNAL).events:
        cls = EVENT_TYPES[EventName(record["event"])]
        bare = {k: v for k, v in record.items() if k in ENVELOPE or k in cls.required}
        event = decode(bare)
        assert event.fields() == {k: v for k, v in bare.items() if k not in ENVELOPE}
