"""The optimiser snapshot is bound to its journal; a journal is bound to its participant.

Foreign or stale ``optimizer.state`` files are rejected (one line, journaled) and the
optimiser is rebuilt from the journal, so day 2 ends exactly as an uninterrupted run;
snapshots written before the binding existed still load. A journal copied from another
participant or study is refused outright. Files written atomically get the journal's
permissions (``0666 & ~umask``).
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
import signal
import stat
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

from hilo_protocol.engine.optimizer_state import (
    SnapshotOwner,
    bind_snapshot,
    populations_digest,
    restore_optimizer,
    unbind_snapshot,
)
from hilo_protocol.optimizer import OptimizerSettings
from hilo_protocol.optimizer.base import pack_snapshot, unpack_snapshot
from hilo_protocol.seeds import derive_seed
from hilo_protocol.storage.atomic import atomic_write
from hilo_protocol.storage.journal import Event, read_journal
from tests.conftest import CLI
from tests.killing import check_study

SHORT = ["protocol=quick", "protocol.optimisation.trial_s=10", "protocol.optimisation.discard_s=2",
         "protocol.validation.trial_s=10", "protocol.final.trial_s=10"]
OWNER = SnapshotOwner("S1", "quick", derive_seed("optimizer", "quick", "S1"))


@dataclass
class DayOne:
    """Day 1 done for S1 (killed once, resumed) and S2, and what the tests compare with."""

    root: Path  # a CLI folder: data/quick/S1 and data/quick/S2 after day 1
    stale: bytes  # S1's optimizer.state after generation 1 (its journal is now at 2)
    reference: bytes  # trials.csv of an uninterrupted two-day run of S1

    def folder(self, pid: str) -> Path:
        return self.root / "data" / "quick" / pid

    def state(self, pid: str) -> bytes:
        return (self.folder(pid) / "optimizer.state").read_bytes()

    def events(self, pid: str = "S1") -> list[Event]:
        return read_journal(self.folder(pid) / "journal.jsonl").events


def _ok(run) -> None:
    assert run.returncode == 0, run.stderr[-3000:]


@pytest.fixture(scope="module")
def day_one(tmp_path_factory: pytest.TempPathFactory) -> DayOne:
    uninterrupted = CLI(tmp_path_factory.mktemp("uninterrupted"))
    for day in (1, 2):
        _ok(uninterrupted.run("+participant=S1", f"day={day}", *SHORT))
    reference_events = read_journal(uninterrupted.participant("S1", "quick") / "journal.jsonl")
    assert not [e for e in reference_events.events if e["event"] == "optimizer_state_rejected"]

    cli = CLI(tmp_path_factory.mktemp("day1"))
    killed = cli.run("+participant=S1", "day=1", *SHORT,
                     HILO_CRASH_AT="journal.after.generation_asked:2")
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    stale = (cli.participant("S1", "quick") / "optimizer.state").read_bytes()
    _ok(cli.run("+participant=S1", "day=1", *SHORT))
    _ok(cli.run("+participant=S2", "day=1", *SHORT))
    return DayOne(cli.cwd, stale,
                  (uninterrupted.participant("S1", "quick") / "trials.csv").read_bytes())


# -- editing snapshots as a careless (or adversarial) user would --------------------------
def legacy(data: bytes) -> bytes:
    """The snapshot as the release before the binding wrote it: the optimiser's bytes."""
    return unbind_snapshot(data)[1]


def edit_binding(data: bytes, **changes: object) -> bytes:
    binding, state = unbind_snapshot(data)
    assert binding is not None
    head = json.dumps({**binding, **changes}, sort_keys=True, separators=(",", ":"))
    return b"HILO-STATE 1 " + head.encode() + b"\n" + state


def edit_generation(state: bytes, generation: int) -> bytes:
    """The optimiser's own generation count rewritten inside its (cmaes) payload."""
    name, payload = unpack_snapshot(state)
    content = pickle.loads(payload)  # our own test file
    content["generation"] = generation
    return pack_snapshot(name, pickle.dumps(content))


def forged(d: DayOne) -> bytes:
    """The stale state claiming generation 2 everywhere, with a consistent checksum."""
    binding, state = unbind_snapshot(d.stale)
    assert binding is not None and binding["generation"] == 1
    state = edit_generation(state, 2)
    return edit_binding(b"HILO-STATE 1 {}\n" + state, **{
        **binding, "generation": 2, "state_sha256": hashlib.sha256(state).hexdigest()})


def damaged_digest(data: bytes) -> bytes:
    binding, _ = unbind_snapshot(data)
    assert binding is not None
    digest = binding["populations_sha256"]
    return edit_binding(data, populations_sha256=("0" if digest[0] != "0" else "1") + digest[1:])


def spliced(d: DayOne) -> bytes:
    """S1's binding line in front of S2's optimiser."""
    return d.state("S1").partition(b"\n")[0] + b"\n" + legacy(d.state("S2"))


# -- in process: every way a snapshot can disagree with the journal ------------------------
SNAPSHOTS: dict[str, tuple[Callable[[DayOne], bytes], str | None]] = {
    "own": (lambda d: d.state("S1"), None),
    "own, written by the release before the binding": (lambda d: legacy(d.state("S1")), None),
    "stale by one generation (lags the journal: replayed)": (lambda d: d.stale, None),
    "stale, earlier release": (lambda d: legacy(d.stale), None),
    "another participant's": (lambda d: d.state("S2"), "belongs to participant S2 of study quick"),
    "another participant's, earlier release": (lambda d: legacy(d.state("S2")),
                                               "mean and σ after generation 2"),
    "another participant's optimiser behind our binding": (spliced, "checksum"),
    "stale, binding's generation count edited": (
        lambda d: edit_binding(d.stale, generation=2), "binding says 2 generations told"),
    "stale, earlier release, generation count edited": (
        lambda d: edit_generation(legacy(d.stale), 2), "mean and σ after generation 2"),
    "stale, generation count and checksum forged": (forged, "digest of generations 1–2"),
    "damaged digest": (lambda d: damaged_digest(d.state("S1")), "digest of generations 1–2"),
    "another study's binding": (lambda d: edit_binding(d.state("S1"), study="pilot"),
                                "of study pilot"),
    "another seed": (lambda d: edit_binding(d.state("S1"), seed=1), "(seed 1)"),
    "garbage": (lambda d: b"HILO-STATE 1 {not json\n" + legacy(d.state("S1")), "unreadable"),
    "not a snapshot": (lambda d: b"\x00" * 64, "unreadable"),
}


@pytest.mark.parametrize("case", list(SNAPSHOTS))
def test_a_snapshot_is_used_only_when_it_matches_the_journal(
        day_one: DayOne, tmp_path: Path, case: str, caplog: pytest.LogCaptureFixture) -> None:
    make, reason = SNAPSHOTS[case]
    events = day_one.events()
    path = tmp_path / "optimizer.state"
    path.write_bytes(make(day_one))
    settings = OptimizerSettings()
    restored = restore_optimizer(settings, OWNER, path, events)
    rebuilt = restore_optimizer(settings, OWNER, tmp_path / "absent.state", events)
    assert rebuilt.rejected is None
    if reason is None:
        assert restored.rejected is None, restored.rejected
        assert not caplog.records
    else:
        assert restored.rejected is not None and reason in restored.rejected
        [line] = [r.getMessage() for r in caplog.records]
        assert "rejected" in line and reason in line and "\n" not in line
    opt, again = restored.optimizer, rebuilt.optimizer
    assert (opt.generation, opt.pending) == (again.generation, again.pending) == (2, False)
    assert [c.sampled for c in opt.ask()] == [c.sampled for c in again.ask()]


def test_a_snapshot_ahead_of_the_journal_is_rejected(day_one: DayOne, tmp_path: Path) -> None:
    events = day_one.events()
    first_told = next(i for i, e in enumerate(events) if e["event"] == "generation_told")
    path = tmp_path / "optimizer.state"
    path.write_bytes(day_one.state("S1"))
    restored = restore_optimizer(OptimizerSettings(), OWNER, path, events[:first_told + 1])
    assert restored.rejected is not None and "ahead of the journal" in restored.rejected
    assert restored.optimizer.generation == 1


def test_the_digest_covers_every_candidate_and_cost(day_one: DayOne) -> None:
    events = day_one.events()
    digest = populations_digest(events, 2, False)
    assert digest == unbind_snapshot(day_one.state("S1"))[0]["populations_sha256"]
    assert populations_digest(events, 3, False) is None  # not journaled
    assert populations_digest(events, 1, False) == unbind_snapshot(day_one.stale)[0][
        "populations_sha256"]
    for kind, field in (("generation_told", "costs"), ("generation_asked", "candidates")):
        for index, event in enumerate(events):
            if event["event"] == kind:
                changed = json.loads(json.dumps(event))
                if field == "costs":
                    changed["costs"][-1] += 1e-12
                else:
                    changed["candidates"][-1]["sampled"][0] += 1e-12
                edited = [*events[:index], changed, *events[index + 1:]]
                assert populations_digest(edited, 2, False) != digest


def test_bind_snapshot_round_trips(day_one: DayOne) -> None:
    binding, state = unbind_snapshot(day_one.state("S1"))
    assert binding is not None
    assert bind_snapshot(state, OWNER, 2, False, day_one.events()) == day_one.state("S1")
    assert binding["participant"] == "S1" and binding["study"] == "quick"
    assert binding["seed"] == OWNER.seed and binding["generation"] == 2


# -- real processes: day 2 after the snapshot was replaced ---------------------------------
DAY_TWO: dict[str, tuple[Callable[[DayOne], bytes], str | None]] = {
    "S2's optimizer.state over S1's": (lambda d: d.state("S2"), "participant S2"),
    "S1's own, as the release before the binding wrote it": (lambda d: legacy(d.state("S1")),
                                                             None),
    "stale, generation count edited": (lambda d: edit_binding(d.stale, generation=2),
                                       "binding says 2"),
    "damaged digest": (lambda d: damaged_digest(d.state("S1")), "digest"),
}
#: Covered in process above; as a real process only in the longer run.
_SLOW = ("damaged digest",)


@pytest.mark.parametrize("case", [
    pytest.param(c, marks=[pytest.mark.slow] if c in _SLOW else []) for c in DAY_TWO])
def test_day_two_after_a_replaced_snapshot_ends_as_an_uninterrupted_run(
        day_one: DayOne, tmp_path: Path, case: str) -> None:
    make, reason = DAY_TWO[case]
    shutil.copytree(day_one.root / "data", tmp_path / "data")
    cli = CLI(tmp_path)
    folder = cli.participant("S1", "quick")
    (folder / "optimizer.state").write_bytes(make(day_one))
    run = cli.run("+participant=S1", "day=2", *SHORT)
    _ok(run)
    check_study(folder, day_one.reference)
    rejected = [e for e in read_journal(folder / "journal.jsonl").events
                if e["event"] == "optimizer_state_rejected"]
    warnings = [line for line in run.stderr.splitlines() if "optimiser snapshot" in line]
    if reason is None:
        assert not rejected and not warnings, run.stderr[-3000:]
    else:
        assert len(rejected) == 1 and reason in rejected[0]["reason"]
        assert len(warnings) == 1 and reason in warnings[0] and "rebuilding" in warnings[0]
    assert unbind_snapshot((folder / "optimizer.state").read_bytes())[0] is not None


# -- a journal of another participant or study ---------------------------------------------
def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else b"<dir>"
            for p in sorted(root.rglob("*"))}


def test_a_journal_copied_from_another_participant_is_refused_whatever_the_flags(
        day_one: DayOne, tmp_path: Path) -> None:
    shutil.copytree(day_one.root / "data", tmp_path / "data")
    cli = CLI(tmp_path)
    folder = cli.participant("S1", "quick")
    shutil.copy(cli.participant("S2", "quick") / "journal.jsonl", folder / "journal.jsonl")
    before = _tree(cli.data)
    for flags in ([], ["accept_config_change=true"], ["day=all"]):
        run = cli.run("+participant=S1", *(["day=2"] if "day=all" not in flags else []),
                      *SHORT, *flags)
        assert run.returncode == 2, run.stderr[-3000:]
        assert "Traceback" not in run.stderr and "configuration changed" not in run.stderr
        [line] = [x for x in run.stderr.splitlines() if "belongs to participant" in x]
        assert "participant S2 of study quick, not to S1 of study quick" in line
        assert "no option overrides this" in line
        assert _tree(cli.data) == before


def test_a_journal_of_another_study_is_refused(day_one: DayOne, tmp_path: Path) -> None:
    cli = CLI(tmp_path)
    pilot = cli.data / "pilot" / "S1"
    pilot.mkdir(parents=True)
    shutil.copy(day_one.folder("S1") / "journal.jsonl", pilot / "journal.jsonl")
    before = _tree(cli.data)
    run = cli.run("+participant=S1", "day=2", *SHORT, "protocol.name=pilot",
                  "accept_config_change=true")
    assert run.returncode == 2, run.stderr[-3000:]
    assert "participant S1 of study quick, not to S1 of study pilot" in run.stderr
    assert "Traceback" not in run.stderr
    assert _tree(cli.data) == before


# -- permissions -----------------------------------------------------------------------------
@contextmanager
def umask(mask: int) -> Iterator[None]:
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o002])
def test_atomic_writes_get_the_journals_permissions(tmp_path: Path, mask: int) -> None:
    target = tmp_path / "trials.csv"
    target.write_bytes(b"old")
    target.chmod(0o600)  # as the release before wrote it
    with umask(mask):
        atomic_write(target, b"new")
        atomic_write(tmp_path / "fresh", b"x")
        with open(tmp_path / "journal.jsonl", "ab"):  # as storage/journal.py opens it
            pass
    assert target.read_bytes() == b"new"
    assert _mode(target) == _mode(tmp_path / "fresh") == _mode(tmp_path / "journal.jsonl")
    assert _mode(target) == 0o666 & ~mask
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


@pytest.mark.parametrize("mask", [0o022, 0o002])
def test_a_sessions_files_are_as_readable_as_its_journal(cli: CLI, mask: int) -> None:
    with umask(mask):
        run = cli.run("+participant=S1", "day=1", *SHORT,
                      HILO_CRASH_AT="journal.after.trial_started:3")
    assert run.returncode == -signal.SIGKILL, run.stderr[-3000:]
    folder = cli.participant("S1", "quick")
    files = [folder / "journal.jsonl", folder / "trials.csv", folder / "optimizer.state",
             *(folder / "sessions").iterdir(), *(folder / "recordings").iterdir()]
    assert len(files) == 5
    assert {f.name: _mode(f) for f in files} == {f.name: 0o666 & ~mask for f in files}


# -- every optimiser: what the engine wrote is used ------------------------------------------
def _journaled_study(name: str, generations: int, pending: bool
                     ) -> tuple[list[Event], bytes]:
    """Events as the engine journals them for ``generations`` bouts, and the snapshot the
    engine would have written after the last of them."""
    from hilo_protocol.optimizer import make_optimizer

    opt = make_optimizer(OptimizerSettings(name=name), OWNER.seed)
    events: list[Event] = []
    for g in range(1, generations + 1 + int(pending)):
        candidates = opt.ask()
        events.append({"event": "generation_asked", "generation": g, "candidates": [
            {"index": c.index, "sampled": list(c.sampled), "applied": list(c.applied)}
            for c in candidates]})
        if g > generations:
            break
        costs = [float(sum((k - 150.0) ** 2 for k in c.applied)) / 1e4 for c in candidates]
        events += [{"event": "trial_completed", "step": f"g{g}/t{c.index}", "generation": g,
                    "candidate": c.index, "cost": {"total": cost}}
                   for c, cost in zip(candidates, costs, strict=True)]
        opt.tell(costs)
        events.append({"event": "generation_told", "generation": g, "costs": costs,
                       "mean": [float(x) for x in opt.mean], "sigma": float(opt.sigma)})
    events = json.loads(json.dumps(events))  # as read back from the journal
    return events, bind_snapshot(opt.save(), OWNER, opt.generation, opt.pending, events)


@pytest.mark.parametrize("pending", [False, True], ids=["told", "pending"])
@pytest.mark.parametrize("name", ["cmaes", "cmaes_noise", "tpe", "surrogate"])
def test_every_optimisers_own_snapshot_is_used(tmp_path: Path, name: str, pending: bool,
                                               caplog: pytest.LogCaptureFixture) -> None:
    events, snapshot = _journaled_study(name, 3, pending)
    path = tmp_path / "optimizer.state"
    for data in (snapshot, legacy(snapshot)):
        path.write_bytes(data)
        restored = restore_optimizer(OptimizerSettings(name=name), OWNER, path, events)
        assert restored.rejected is None, restored.rejected
        assert (restored.optimizer.generation, restored.optimizer.pending) == (3, pending)
    assert not caplog.records
    other = SnapshotOwner("S2", "quick", derive_seed("optimizer", "quick", "S2"))
    path.write_bytes(bind_snapshot(legacy(snapshot), other, 3, pending, events))
    assert "participant S2" in (restore_optimizer(OptimizerSettings(name=name), OWNER, path,
                                                  events).rejected or "")
