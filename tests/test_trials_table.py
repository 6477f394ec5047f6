"""``trials.csv`` rendered after every trial: the rows kept between rewrites are the
rows a rendering from scratch gives."""

from __future__ import annotations

from typing import Any

from hilo_protocol.engine.trials_table import TrialsTable, render_trials_csv


def completed(seq: int | None, step: str, attempt: int, cost: float) -> dict[str, Any]:
    event: dict[str, Any] = {
        "event": "trial_completed", "step": step, "attempt": attempt, "day": 1,
        "phase": "optimisation", "generation": 1, "candidate": 0,
        "trained_stiffness": [100.0 + cost, 250.5], "sampled": [101.0, 249.0],
        "cost": {"total": cost, "effort": 0.1, "tracking": cost - 0.2, "stiffness": 0.1}}
    if seq is not None:
        event["seq"] = seq
    return event


def test_each_rewrite_is_the_whole_table_from_scratch() -> None:
    events: list[dict[str, Any]] = [{"event": "session_started", "seq": 1}]
    table = TrialsTable()
    for i in range(1, 6):
        events.append(completed(10 + i, f"d1/bout1/trial{i}", 1, 0.5 + i / 7))
        assert table.render(events) == render_trials_csv(events)
    # a rejection after the trial's row was kept, a re-run, and events without seq
    events.append({"event": "trial_rejected", "seq": 20, "step": "d1/bout1/trial2",
                   "attempt": 1})
    events.append(completed(21, "d1/bout1/trial2", 2, 0.9))
    events.append(completed(None, "d1/bout1/trial6", 1, 1.25))
    rendered = table.render(events)
    assert rendered == render_trials_csv(events)
    lines = rendered.decode().splitlines()
    assert len(lines) == 1 + 6 and lines[0].startswith("day,step,phase")
    assert [line.split(",")[1] for line in lines[1:]] == [
        "d1/bout1/trial1", "d1/bout1/trial3", "d1/bout1/trial4", "d1/bout1/trial5",
        "d1/bout1/trial2", "d1/bout1/trial6"]
