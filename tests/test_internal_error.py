"""A bug of ours mid-session is not a traceback: safe state, journaled, one line, resumable.

``HILO_CRASH_AT=name:n:raise`` raises an unexpected exception at a named point, as a
bug would. The session must take the device to its safe state, journal the cut-short
trial and ``session_interrupted`` with the error, save the traceback beside the
session's config copy, say one line (no traceback on the terminal), exit with
``EXIT_INTERNAL_ERROR``, and the same command must then resume to the table an
uninterrupted run writes.
"""

from __future__ import annotations

import json

from hilo_protocol.errors import EXIT_INTERNAL_ERROR
from hilo_protocol.storage.events import EventName
from tests.conftest import CLI

SHORT = ["protocol=quick", "protocol.familiarisation.duration_s=4",
         "protocol.optimisation.trial_s=3", "protocol.optimisation.discard_s=1",
         "protocol.optimisation.break_s=2", "protocol.validation.trial_s=3",
         "protocol.validation.discard_s=1", "protocol.final.trial_s=3",
         "protocol.final.discard_s=1", "console=plain"]


def test_an_internal_error_stops_safely_in_one_line_and_the_day_resumes(cli: CLI) -> None:
    run = cli.run("+participant=S1", *SHORT, HILO_CRASH_AT="trial.after_samples:3:raise")
    assert run.returncode == EXIT_INTERNAL_ERROR, run.stderr[-2000:]
    assert "Traceback" not in run.stderr + run.stdout
    lines = [ln for ln in run.stderr.splitlines() if "internal error (a bug" in ln]
    assert len(lines) == 1 and "InjectedBug" in lines[0] and "rerun" in lines[0]
    folder = cli.participant("S1", "quick")
    events = [json.loads(line) for line in (folder / "journal.jsonl").read_text().splitlines()]
    aborted = [e for e in events if e["event"] == EventName.trial_aborted]
    assert len(aborted) == 1 and aborted[0]["reason"].startswith("internal error: InjectedBug")
    last = events[-1]
    assert last["event"] == EventName.session_interrupted
    assert last["traceback_file"] == "sessions/d1-session01-error.txt"
    saved = (folder / last["traceback_file"]).read_text()
    assert saved.startswith("Traceback") and "InjectedBug" in saved

    resumed = cli.run("+participant=S1", *SHORT)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    whole = CLI(cli.cwd / "whole")
    whole.cwd.mkdir()
    assert whole.run("+participant=S1", *SHORT).returncode == 0
    table = (folder / "trials.csv").read_text()
    assert table == (whole.participant("S1", "quick") / "trials.csv").read_text()
