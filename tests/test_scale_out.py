"""Scale-out (docs/scale-out.md): virtual participants, ``day=all`` and parallel multiruns.

Real processes throughout: Hydra's joblib launcher with two workers, submitit's local
executor, the sequential (basic) launcher as the "one at a time" reference, and the
data folders they leave.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from datetime import datetime
from pathlib import Path

import pytest

from hilo_protocol.storage.journal import read_journal
from hilo_protocol.storage.lock import ParticipantLock
from tests.conftest import CLI, cli_command

QUICK = ["protocol=quick"]
VIRTUAL = ["+participant=virtual"]
JOBLIB2 = ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"]
SEEDS = (1, 2, 3)


def folder(cli: CLI, pid: str) -> Path:
    return cli.participant(pid, "quick")


def trials(cli: CLI, pid: str) -> bytes:
    return (folder(cli, pid) / "trials.csv").read_bytes()


def events(cli: CLI, pid: str) -> list[dict]:
    return read_journal(folder(cli, pid) / "journal.jsonl").events


def sweep_jobs(cli: CLI) -> list[dict]:
    """Every job's result.json of the one multirun run in ``cli``'s folder, in job order."""
    sweeps = list((cli.cwd / "multirun").iterdir())
    assert len(sweeps) == 1, sweeps
    return sorted((json.loads(p.read_text()) for p in sweeps[0].glob("*/result.json")),
                  key=lambda r: r["job"])


def job_interval(log: str) -> tuple[datetime, datetime]:
    """First and last time stamp of a job's log (``2026-12-14 05:30:18,298 INFO ...``)."""
    stamps = [datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")
              for line in log.splitlines() if line[:4].isdigit()]
    return stamps[0], stamps[-1]


def assert_complete(cli: CLI, pid: str) -> None:
    kinds = [e["event"] for e in events(cli, pid)]
    assert [e["day"] for e in events(cli, pid) if e["event"] == "day_completed"] == [1, 2]
    steps = [e["step"] for e in events(cli, pid) if e["event"] == "trial_completed"]
    assert len(steps) == len(set(steps)), "a trial completed twice"
    assert kinds[-1] == "session_ended"


@pytest.fixture(scope="module")
def one_at_a_time(tmp_path_factory: pytest.TempPathFactory) -> CLI:
    """V1–V3, both days, one job after the other (the basic launcher, one process)."""
    cli = CLI(tmp_path_factory.mktemp("serial"))
    run = cli.run("--multirun", *VIRTUAL, "participant.seed=1,2,3", "day=1,2", *QUICK)
    assert run.returncode == 0, run.stderr[-3000:]
    return cli


@pytest.mark.slow
def test_joblib_multirun_two_workers_equals_one_at_a_time(cli: CLI,
                                                          one_at_a_time: CLI) -> None:
    run = cli.run("--multirun", *JOBLIB2, *VIRTUAL, "participant.seed=range(1,4)", "day=all",
                  *QUICK)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    assert "3 jobs done" in run.stderr
    assert sorted(p.name for p in (cli.data / "quick").iterdir()) == ["V1", "V2", "V3"]
    pids = set()
    for seed in SEEDS:
        pid = f"V{seed}"
        assert trials(cli, pid) == trials(one_at_a_time, pid)  # byte for byte
        assert_complete(cli, pid)
        pids |= {e["pid"] for e in events(cli, pid) if e["event"] == "session_started"}
    assert len(pids) >= 2, "the jobs ran in a single worker"
    assert len({trials(cli, f"V{s}") for s in SEEDS}) == 3  # three different people
    # each job: its own sweep subfolder with its result and its log
    jobs = sweep_jobs(cli)
    assert [(j["job"], j["participant"], j["exit_code"]) for j in jobs] == [
        (0, "V1", 0), (1, "V2", 0), (2, "V3", 0)]
    intervals = []
    for job in range(3):
        log = next((cli.cwd / "multirun").glob(f"*/{job}/hilo-protocol.log")).read_text()
        assert f"day=all for V{job + 1}" in log and "day 2 complete" in log
        intervals.append(job_interval(log))
    (a0, a1), (b0, b1) = intervals[0], intervals[1]
    assert a0 < b1 and b0 < a1, f"jobs 0 and 1 did not run at the same time: {intervals}"
    # plain lines naming the participant: the workers have no terminal of their own
    assert "[V2] d1/bout1/trial1" in run.stderr
    assert "\x1b[" not in run.stderr + run.stdout


@pytest.mark.slow
def test_day_all_equals_day_1_then_day_2(cli: CLI, one_at_a_time: CLI) -> None:
    run = cli.run(*VIRTUAL, "participant.seed=2", "day=all", *QUICK)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "day=all for V2: days 1, 2 of 2 to run" in run.stderr
    assert trials(cli, "V2") == trials(one_at_a_time, "V2")
    kinds = [e["event"] for e in events(cli, "V2")]
    assert kinds == [e["event"] for e in events(one_at_a_time, "V2")]
    assert sorted(p.name for p in (folder(cli, "V2") / "sessions").iterdir()) == [
        "d1-session01.yaml", "d2-session02.yaml"]
    assert "day: 2" in (folder(cli, "V2") / "sessions" / "d2-session02.yaml").read_text()
    # run again: every day is complete, nothing is touched
    before = (folder(cli, "V2") / "journal.jsonl").read_bytes()
    again = cli.run(*VIRTUAL, "participant.seed=2", "day=all", *QUICK)
    assert again.returncode == 0
    assert "all 2 days are complete" in again.stderr
    assert (folder(cli, "V2") / "journal.jsonl").read_bytes() == before


@pytest.mark.slow
def test_day_all_resumes_after_a_partial_run(cli: CLI, one_at_a_time: CLI) -> None:
    args = [*VIRTUAL, "participant.seed=3", *QUICK, "day=all"]
    # dies (a power cut) in day 2: day 1 has 20 trials
    killed = cli.run(*args, HILO_CRASH_AT="journal.after.trial_completed:28")
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert [e["day"] for e in events(cli, "V3") if e["event"] == "day_completed"] == [1]
    run = cli.run(*args)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "day=all for V3: day 2 of 2 to run" in run.stderr
    assert "resuming day 2 at bout 2, trial 2 of 7" in run.stderr
    assert trials(cli, "V3") == trials(one_at_a_time, "V3")
    assert_complete(cli, "V3")


@pytest.mark.parametrize(("day", "shown"), [("0", "got 0"), ("x", "got 'x'"),
                                             ("9", "got 9"), ("-1", "got -1")])
def test_a_bad_day_is_one_line(cli: CLI, day: str, shown: str) -> None:
    run = cli.run(*VIRTUAL, f"day={day}", *QUICK)
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1, run.stderr
    assert run.stderr.startswith("hilo-protocol: error: invalid config: day must be between "
                                 "1 and protocol.days=2, or 'all', ")
    assert shown in run.stderr
    assert not cli.data.exists()


@pytest.mark.slow
def test_a_participant_in_use_is_refused_and_the_others_run(cli: CLI) -> None:
    busy = folder(cli, "V1")
    busy.mkdir(parents=True)
    with ParticipantLock(busy):  # another process runs V1
        run = cli.run("--multirun", *JOBLIB2, *VIRTUAL, "participant.seed=1,2", "day=all",
                      *QUICK)
    assert run.returncode == 2, run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    assert "1 of 2 jobs failed" in run.stderr
    assert f"participant folder {busy} is in use by process {os.getpid()}" in run.stderr
    assert "twice in the sweep?" in run.stderr
    assert not (busy / "journal.jsonl").exists()  # nothing written
    assert not any(busy.glob("*/*"))
    assert_complete(cli, "V2")
    assert [j["exit_code"] for j in sweep_jobs(cli)] == [2, 0]


@pytest.mark.slow
def test_the_same_participant_twice_in_a_sweep_corrupts_nothing(cli: CLI,
                                                               one_at_a_time: CLI) -> None:
    run = cli.run("--multirun", *JOBLIB2, *VIRTUAL, "participant.seed=1,1", "day=all",
                  *QUICK)
    codes = sorted(j["exit_code"] for j in sweep_jobs(cli))
    # the second is refused by the lock, or (if it started after the first had finished
    # every day) finds nothing to do
    assert codes in ([0, 0], [0, 2]), run.stderr[-3000:]
    assert run.returncode == codes[-1]
    if codes[-1]:
        assert "is in use by process" in run.stderr and "twice in the sweep?" in run.stderr
    assert trials(cli, "V1") == trials(one_at_a_time, "V1")
    assert_complete(cli, "V1")


@pytest.mark.slow
def test_submitit_local_runs_two_participants(cli: CLI, one_at_a_time: CLI) -> None:
    run = cli.run("--multirun", "hydra/launcher=submitit_local", *VIRTUAL,
                  "participant.seed=1,2", "day=all", *QUICK)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "2 jobs done" in run.stderr
    for pid in ("V1", "V2"):
        assert trials(cli, pid) == trials(one_at_a_time, pid)
    logs = list((cli.cwd / "multirun").glob("*/.submitit/*/*_log.err"))
    assert len(logs) == 2 and any("[V2] day 2 complete" in p.read_text() for p in logs)


@pytest.mark.alone
@pytest.mark.slow
def test_ctrl_c_stops_a_parallel_multirun_safely_and_it_resumes(cli: CLI,
                                                                one_at_a_time: CLI) -> None:
    args = ["--multirun", *JOBLIB2, *VIRTUAL, "participant.seed=1,2,3", "day=all", *QUICK]
    # realtime: slow enough to be caught in a trial; the process group is the terminal's
    proc = subprocess.Popen([*cli_command(), *args, "realtime=true"], cwd=cli.cwd,
                            env=cli.env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    journals = [folder(cli, p) / "journal.jsonl" for p in ("V1", "V2")]
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and not all(
            j.exists() and b"trial_started" in j.read_bytes() for j in journals):
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C
    _out, err = proc.communicate(timeout=90)
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err
    assert "no new ones start" in err
    for pid in ("V1", "V2"):
        kinds = [e["event"] for e in events(cli, pid)]
        assert kinds[-1] == "session_interrupted" and "trial_aborted" in kinds
    assert not folder(cli, "V3").exists()  # queued: never started
    assert "day 1 of V3 not started" in err
    run = cli.run(*args)  # the same command (without realtime) resumes everyone
    assert run.returncode == 0, run.stderr[-3000:]
    for pid in ("V1", "V2", "V3"):
        assert_complete(cli, pid)
    assert trials(cli, "V3") == trials(one_at_a_time, "V3")


def test_launcher_configs_compose_and_a_typo_is_one_line(cli: CLI) -> None:
    run = cli.run("hydra/launcher=slurm", *VIRTUAL, "--cfg", "hydra", "-p", "hydra.launcher")
    assert run.returncode == 0, run.stderr
    assert "SlurmLauncher" in run.stdout and "cpus_per_task: 1" in run.stdout
    assert "array_parallelism: 64" in run.stdout and "partition: null" in run.stdout
    run = cli.run("--multirun", "hydra/launcher=slrum", *VIRTUAL)
    assert run.returncode == 2 and run.stderr.count("\n") == 1, run.stderr
    assert "unknown hydra/launcher 'slrum' (available: basic, joblib, slurm, " in run.stderr
    # a lab's own launcher file in its --config-dir is found (and may extend ours)
    lab = cli.cwd / "mylab" / "hydra" / "launcher"
    lab.mkdir(parents=True)
    (lab / "bigmem.yaml").write_text("defaults:\n  - slurm\n  - _self_\nmem_gb: 8\n")
    run = cli.run("--config-dir", str(cli.cwd / "mylab"), "hydra/launcher=bigmem", *VIRTUAL,
                  "--cfg", "hydra", "-p", "hydra.launcher")
    assert run.returncode == 0, run.stderr
    assert "mem_gb: 8" in run.stdout and "cpus_per_task: 1" in run.stdout


def test_virtual_participant_is_named_by_its_seed(cli: CLI) -> None:
    run = cli.run(*VIRTUAL, "participant.seed=42", "--cfg", "job", "--resolve", "-p",
                  "participant")
    assert run.returncode == 0, run.stderr
    assert "id: V42" in run.stdout and "seed: 42" in run.stdout
