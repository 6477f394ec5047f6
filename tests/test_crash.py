"""Kill the real CLI (SIGKILL at random instants and at named crash points) and resume.

The study must end exactly as an uninterrupted run with the same seed: identical
``trials.csv``, every step completed once, a journal that parses. ``bench/crash_soak.py``
runs the same with as many kills as asked for.
"""

from __future__ import annotations

import json
import random
import signal
import subprocess
import time
from pathlib import Path

import pytest

from hilo_protocol.storage.journal import read_journal
from tests.conftest import CLI, communicate_or_dump
from tests.killing import check_study, soak

#: A short study: the paper's structure with short trials (≈ 1 s of CPU per day).
SHORT = ["protocol=quick", "protocol.optimisation.trial_s=10", "protocol.optimisation.discard_s=2",
         "protocol.validation.trial_s=10", "protocol.final.trial_s=10"]


def in_first_trial(cli: CLI) -> tuple[subprocess.Popen[str], Path]:
    """S1's day 1 in real time, in a process of its own, once its first trial has
    started (or 60 s on); the process and its journal."""
    proc = cli.popen("+participant=S1", "day=1", *SHORT, "realtime=true")
    journal = study(cli) / "journal.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (
            journal.exists() and b"trial_started" in journal.read_bytes()):
        time.sleep(0.1)
    return proc, journal


def study(cli: CLI, pid: str = "S1") -> Path:
    return cli.participant(pid, "quick")


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    cli = CLI(tmp_path_factory.mktemp("reference"))
    for day in (1, 2):
        run = cli.run("+participant=S1", f"day={day}", *SHORT)
        assert run.returncode == 0, run.stderr
    return (study(cli) / "trials.csv").read_bytes()


@pytest.mark.slow
def test_random_kills_over_both_days_end_as_an_uninterrupted_run(tmp_path: Path,
                                                                  reference: bytes) -> None:
    def folder(n: int) -> CLI:
        (tmp_path / str(n)).mkdir()
        return CLI(tmp_path / str(n))

    result = soak(folder, ["+participant=S1", *SHORT], "quick/S1", reference, 10,
                  random.Random(20261214), max_delay_s=3.0)
    assert result.kills >= 10, result


def test_sigint_stops_safely_and_resumes(cli: CLI, reference: bytes) -> None:
    proc, journal = in_first_trial(cli)
    proc.send_signal(signal.SIGINT)
    _out, err = communicate_or_dump(proc, 60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    kinds = [e["event"] for e in read_journal(journal).events]
    assert kinds[-1] == "session_interrupted" and "trial_aborted" in kinds
    recordings = list((study(cli) / "recordings").glob("*.mcap"))
    from hilo_protocol.recording.reader import Recording
    assert recordings and all(Recording(p).complete for p in recordings)
    for day in (1, 2):
        assert cli.run("+participant=S1", f"day={day}", *SHORT).returncode == 0
    check_study(study(cli), reference)


@pytest.mark.slow  # real time: once (CI, every core saturated) the session had not ended
@pytest.mark.alone  # 60 s after its SIGTERM — like test_feedback's Ctrl-C: cause not found
def test_sigterm_is_a_graceful_stop_too(cli: CLI) -> None:
    proc, journal = in_first_trial(cli)
    proc.terminate()
    _out, err = communicate_or_dump(proc, 60)
    assert proc.returncode == 130, err
    assert read_journal(journal).events[-1]["reason"] == "SIGTERM"


@pytest.mark.slow  # real time
@pytest.mark.alone
def test_sigusr1_prints_every_threads_stack_and_the_session_goes_on(cli: CLI) -> None:
    """What a session that does not stop is doing: the README's ``kill -USR1``."""
    proc, journal = in_first_trial(cli)
    proc.send_signal(signal.SIGUSR1)
    time.sleep(1.0)
    assert proc.poll() is None  # it goes on
    proc.send_signal(signal.SIGINT)
    _out, err = communicate_or_dump(proc, 60)
    assert proc.returncode == 130, err
    assert "Current thread 0x" in err and "in run_session" in err  # the main thread
    assert read_journal(journal).events[-1]["reason"] == "SIGINT"


def test_second_process_is_refused_with_the_holder(cli: CLI) -> None:
    proc = cli.popen("+participant=S1", "day=1", *SHORT, "realtime=true")
    lock = study(cli) / ".lock"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (lock.exists() and lock.read_text()):
        time.sleep(0.1)
    holder = json.loads(lock.read_text())
    second = cli.run("+participant=S1", "day=1", *SHORT)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=60)
    assert second.returncode == 2
    assert f"process {holder['pid']}" in second.stderr and "Traceback" not in second.stderr


def test_torn_last_line_and_corrupted_line(cli: CLI, reference: bytes) -> None:
    run = cli.run("+participant=S1", "day=1", *SHORT, HILO_CRASH_AT="journal.mid_write:30")
    assert run.returncode == -signal.SIGKILL
    journal = study(cli) / "journal.jsonl"
    assert not journal.read_bytes().endswith(b"\n")  # torn
    assert cli.run("+participant=S1", "day=1", *SHORT).returncode == 0
    assert cli.run("+participant=S1", "day=2", *SHORT).returncode == 0
    check_study(study(cli), reference)
    data = journal.read_bytes().split(b"\n")
    data[5] = data[5].replace(b'"day":1', b'"day":3')
    journal.write_bytes(b"\n".join(data))
    before = journal.read_bytes()
    bad = cli.run("+participant=S1", "day=2", *SHORT)
    assert bad.returncode == 2 and "line 6" in bad.stderr and "checksum" in bad.stderr
    assert "Traceback" not in bad.stderr
    assert journal.read_bytes() == before


def test_edited_config_between_sessions_is_refused(cli: CLI) -> None:
    run = cli.run("+participant=S1", "day=1", *SHORT,
                  HILO_CRASH_AT="journal.after.trial_completed:4")
    assert run.returncode == -signal.SIGKILL
    edited = cli.run("+participant=S1", "day=1", *SHORT, "cost.w_effort=5")
    assert edited.returncode == 2
    assert "cost.w_effort: 3.0 → 5.0" in edited.stderr
    accepted = cli.run("+participant=S1", "day=1", *SHORT, "cost.w_effort=5",
                       "accept_config_change=true")
    assert accepted.returncode == 0, accepted.stderr
