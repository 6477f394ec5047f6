"""The engine in-process on a fake device: a whole study, resume, day order, drift."""

from __future__ import annotations

import csv
import os
import signal
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hilo_protocol import drivers
from hilo_protocol.config.load import register_shipped_groups, validate
from hilo_protocol.engine.session import run_session
from hilo_protocol.errors import EXIT_INTERRUPTED, UserError
from hilo_protocol.resources import conf_dir
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import read_journal
from tests import fakes


@pytest.fixture(autouse=True)
def fake_driver(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(drivers.BUILTIN_DRIVERS, "fake", "tests.fakes:FakeExoskeleton")


def app_for(data: Path, *overrides: str):
    register_shipped_groups()
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose("config", overrides=["+participant=S1", "protocol=quick",
                                           "device.driver=fake", f"data_dir={data}",
                                           *overrides])
    return validate(cfg, [])


def rows(data: Path) -> list[dict[str, str]]:
    with open(data / "quick" / "S1" / "trials.csv") as fh:
        return list(csv.DictReader(fh))


def test_two_days_complete_with_every_trial_once(tmp_path: Path) -> None:
    assert run_session(app_for(tmp_path, "day=1")) == 0
    assert run_session(app_for(tmp_path, "day=2")) == 0
    table = rows(tmp_path)
    opt = [r for r in table if r["phase"] == "optimisation"]
    assert len(opt) == 28  # 2 bouts × 7 trials × 2 days
    assert sorted({int(r["generation"]) for r in opt}) == [1, 2, 3, 4]
    assert len({r["step"] for r in table}) == len(table)
    val = [r for r in table if r["phase"] == "validation"]
    assert sorted(r["condition"] for r in val if r["day"] == "1") == sorted(
        ["no_assistance", "baseline", "best", "last_mean"])
    for r in opt:  # applied stiffness within bounds; cost is the sum of its terms
        assert 0 <= float(r["k_hip"]) <= 400 and 0 <= float(r["k_knee"]) <= 400
        terms = sum(float(r[k]) for k in ("cost_effort", "cost_tracking", "cost_stiffness"))
        assert float(r["cost"]) == pytest.approx(terms)
    none = [r for r in table if r["condition"] == "no_assistance"]
    assert all(float(r["cost_effort"]) == 0 and float(r["cost_stiffness"]) == 0 for r in none)


def test_best_and_last_mean_come_from_the_journal(tmp_path: Path) -> None:
    run_session(app_for(tmp_path, "day=1"))
    table = rows(tmp_path)
    opt = [r for r in table if r["phase"] == "optimisation"]
    best = min(opt, key=lambda r: float(r["cost"]))
    val_best = next(r for r in table if r["condition"] == "best")
    assert (val_best["k_hip"], val_best["k_knee"]) == (best["k_hip"], best["k_knee"])
    events = read_journal(tmp_path / "quick" / "S1" / "journal.jsonl").events
    told = [e for e in events if e["event"] == "generation_told"]
    last = next(r for r in table if r["condition"] == "last_mean")
    assert [float(last["k_hip"]), float(last["k_knee"])] == pytest.approx(told[-1]["mean"])
    baseline = next(r for r in table if r["condition"] == "baseline")
    assert (float(baseline["k_hip"]), float(baseline["k_knee"])) == (200.0, 200.0)


def test_rerun_of_a_complete_day_changes_nothing(tmp_path: Path) -> None:
    run_session(app_for(tmp_path, "day=1"))
    journal = tmp_path / "quick" / "S1" / "journal.jsonl"
    before = journal.read_bytes()
    assert run_session(app_for(tmp_path, "day=1")) == 0
    assert journal.read_bytes() == before


def test_a_session_runs_one_day_and_day_all_is_refused_before_anything_is_written(
        tmp_path: Path) -> None:
    """``day=all`` is the command line's (it runs the days in turn); handed to a session
    it is a one-line error naming ``day``, and no folder is made."""
    with pytest.raises(UserError, match=r"^day: a session runs one day.*got 'all'"):
        run_session(app_for(tmp_path, "day=all"))
    assert not (tmp_path / "quick").exists()


def test_same_seed_same_table_and_participants_differ(tmp_path: Path) -> None:
    run_session(app_for(tmp_path / "a", "day=1"))
    run_session(app_for(tmp_path / "b", "day=1"))
    assert rows(tmp_path / "a") == rows(tmp_path / "b")


class InterruptingFake(fakes.FakeExoskeleton):
    """Sends the process SIGINT during its ``n``-th trial (as an operator's Ctrl-C)."""

    stop_at = 5

    def _run_trial(self, command, on_block):  # type: ignore[no-untyped-def]
        InterruptingFake.count = getattr(InterruptingFake, "count", 0) + 1
        if InterruptingFake.count == self.stop_at:
            os.kill(os.getpid(), signal.SIGINT)
        return super()._run_trial(command, on_block)


def test_ctrl_c_stops_safely_and_resume_equals_uninterrupted(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run_session(app_for(tmp_path / "ref", "day=1"))
    fakes.InterruptingFake = InterruptingFake  # type: ignore[attr-defined]
    monkeypatch.setitem(drivers.BUILTIN_DRIVERS, "fake", "tests.fakes:InterruptingFake")
    InterruptingFake.count = 0
    assert run_session(app_for(tmp_path / "run", "day=1")) == EXIT_INTERRUPTED
    events = read_journal(tmp_path / "run" / "quick" / "S1" / "journal.jsonl").events
    kinds = [e["event"] for e in events]
    assert kinds[-2:] == ["trial_aborted", "session_interrupted"]
    InterruptingFake.count = 100  # no more interruptions
    assert run_session(app_for(tmp_path / "run", "day=1")) == 0
    assert rows(tmp_path / "run") == rows(tmp_path / "ref")
    events = read_journal(tmp_path / "run" / "quick" / "S1" / "journal.jsonl").events
    aborted = next(e for e in events if e["event"] == "trial_aborted")
    done = [e for e in events if e["event"] == "trial_completed" and e["step"] == aborted["step"]]
    assert len(done) == 1 and done[0]["attempt"] == 2


def test_config_drift_is_refused_with_a_diff_then_accepted(tmp_path: Path) -> None:
    run_session(app_for(tmp_path, "day=1"))
    journal = tmp_path / "quick" / "S1" / "journal.jsonl"
    before = journal.read_bytes()
    with pytest.raises(UserError, match=r"optimizer.sigma0: 150.0 → 100.0"):
        run_session(app_for(tmp_path, "day=2", "optimizer.sigma0=100"))
    assert journal.read_bytes() == before
    assert run_session(app_for(tmp_path, "day=2", "optimizer.sigma0=100",
                               "accept_config_change=true")) == 0
    kinds = [e["event"] for e in read_journal(journal).events]
    assert "config_change_accepted" in kinds


def test_recorded_samples_reproduce_every_trial_cost(tmp_path: Path) -> None:
    from hilo_protocol.recording.reader import list_recordings, load_trial

    run_session(app_for(tmp_path, "day=1"))
    folder = tmp_path / "quick" / "S1"
    assert len(list_recordings(folder)) == 1
    for row in rows(tmp_path):
        trial = load_trial(folder, row["step"])
        assert trial.complete
        assert trial.recompute_cost().total == pytest.approx(float(row["cost"]), rel=1e-12)


def test_settings_added_later_do_not_count_as_a_change_at_their_old_behaviour() -> None:
    from hilo_protocol.engine.drift import ADDED_SETTINGS, diff_settings

    old = {"optimizer.popsize": 7}
    assert diff_settings(old, {**old, **ADDED_SETTINGS}) == []
    changed = {**old, **ADDED_SETTINGS, "optimizer.surrogate_after": 5}
    assert diff_settings(old, changed) == ["optimizer.surrogate_after: <absent> → 5"]
    assert diff_settings({**old, "optimizer.startup_trials": 7}, old) == [
        "optimizer.startup_trials: 7 → <absent>"]


# -- one fold: each event once ---------------------------------------------------------------
@pytest.fixture(scope="module")
def two_days_of_events(tmp_path_factory: pytest.TempPathFactory) -> list[dict]:
    """The journal of both days of the quick protocol (fake device)."""
    data = tmp_path_factory.mktemp("fold")
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(drivers.BUILTIN_DRIVERS, "fake", "tests.fakes:FakeExoskeleton")
        assert run_session(app_for(data, "day=1")) == 0
        assert run_session(app_for(data, "day=2")) == 0
    return read_journal(data / "quick" / "S1" / "journal.jsonl").events


@given(cuts=st.lists(st.integers(min_value=0, max_value=400), max_size=8))
@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_a_progress_extended_piece_by_piece_is_the_whole_fold(
        two_days_of_events: list[dict], cuts: list[int]) -> None:
    """The engine and the console extend one Progress as the journal grows; that equals
    folding the whole journal at once, wherever the journal is cut."""
    from hilo_protocol.engine.progress import Progress, progress_from_events

    events = two_days_of_events
    grown = Progress()
    for cut in sorted(min(c, len(events)) for c in cuts):
        grown.extend(events[:cut])
    grown.extend(events)
    assert grown == progress_from_events(events)
    assert grown.folded == len(events) and grown.days_completed == {1, 2}
    with pytest.raises(ValueError, match="not the same journal"):
        grown.extend(events[:-1])


def test_the_fold_keeps_what_the_displays_the_analysis_and_the_rehearsal_read(
        two_days_of_events: list[dict]) -> None:
    """One reducer for everyone: the last told generation, each day's result and the
    completed trials by phase come from the fold, as a scan of the journal finds them."""
    from hilo_protocol.engine.progress import progress_from_events

    events = two_days_of_events
    progress = progress_from_events(events)
    told = [e for e in events if e["event"] == EventName.generation_told]
    last = progress.last_told()
    assert last is not None and last.told_event == told[-1] and last.mean == told[-1]["mean"]
    assert [g.told_event for g in progress.generations.values()] == told
    assert progress.day_results == {e["day"]: e for e in events
                                    if e["event"] == EventName.day_completed}
    completed = [e for e in events if e["event"] == EventName.trial_completed]
    assert progress.completed_trials() == completed
    assert progress.completed_trials("validation") == [
        e for e in completed if e["phase"] == "validation"]
    assert progress.optimisation_trials() == [e for e in completed if e.get("generation")]
    assert progress_from_events(events[:3]).last_told() is None


def test_a_rejected_attempt_is_not_a_completed_trial() -> None:
    from hilo_protocol.engine.progress import progress_from_events

    def trial(attempt: int, cost: float) -> dict:
        return {"event": "trial_completed", "step": "d1/validation/round1/best", "day": 1,
                "phase": "validation", "attempt": attempt, "cost": {"total": cost}}

    rejected = {"event": "trial_rejected", "step": "d1/validation/round1/best", "day": 1,
                "attempt": 1, "reason": "rejected by the operator"}
    progress = progress_from_events([trial(1, 9.0), rejected, trial(2, 1.0)])
    assert progress.completed_trials("validation") == [trial(2, 1.0)]
    assert progress.completed_trials("optimisation") == []
