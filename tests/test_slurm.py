"""``hydra/launcher=slurm`` on a real (one-node, private) SLURM cluster (docs/scale-out.md).

The cluster is tests/slurm_cluster.py's: munged, slurmctld and slurmd of Debian's
slurm-wlm, started for the session (the ``slurm_cluster`` fixture, tests/conftest.py) and
stopped after it; without accounting storage, as a small lab cluster may be. The jobs
are real SLURM array tasks (sbatch, srun, slurmstepd), cancelled with ``scancel`` as an
operator (or a preemption) would; a job is held in the middle of a trial by stopping its
process (SIGSTOP), which SLURM does not see.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from hilo_protocol.storage.journal import read_journal
from hilo_protocol.storage.lock import ParticipantLock
from tests.conftest import CLI, cli_command
from tests.slurm_cluster import SlurmCluster
from tests.test_scale_out import assert_complete, events, folder, trials

pytestmark = [pytest.mark.slow, pytest.mark.alone]

QUICK = ["protocol=quick", "day=all"]
SLURM = ["--multirun", "hydra/launcher=slurm", "+participant=virtual"]
NO_ACCOUNTING = "SLURM accounting is disabled on this cluster (sacct); following the jobs " \
                "with squeue instead"


class SlurmCLI(CLI):
    """The CLI with the test cluster's ``SLURM_CONF`` (sbatch passes it on to the jobs)."""

    def __init__(self, cwd: Path, cluster: SlurmCluster) -> None:
        super().__init__(cwd)
        self.cluster = cluster

    def env(self, **extra: str) -> dict[str, str]:
        return super().env(**self.cluster.env(), **extra)


@pytest.fixture
def slurm(tmp_path: Path, slurm_cluster: SlurmCluster) -> SlurmCLI:
    """A CLI runner on the test cluster, in an empty temporary folder."""
    return SlurmCLI(tmp_path, slurm_cluster)


@pytest.fixture(scope="module")
def one_at_a_time(tmp_path_factory: pytest.TempPathFactory) -> CLI:
    """V1–V3, every day, one after the other in one process (the basic launcher)."""
    cli = CLI(tmp_path_factory.mktemp("serial"))
    run = cli.run("--multirun", "+participant=virtual", "participant.seed=1,2,3", *QUICK)
    assert run.returncode == 0, run.stderr[-3000:]
    return cli


def journal_kinds(cli: CLI, pid: str) -> list[str]:
    journal = folder(cli, pid) / "journal.jsonl"
    return [e["event"] for e in read_journal(journal).events] if journal.exists() else []


def stopped(pid: int) -> bool:
    """Whether process ``pid`` is stopped (SIGSTOP) — state T in /proc/<pid>/stat."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat[stat.rindex(")") + 2] in "Tt"


def freeze_mid_trial(cli: SlurmCLI, pid: str, proc: subprocess.Popen[str]) -> int:
    """Stop (SIGSTOP) the participant's job process while one of its trials is running.

    Its process id is the journal's (session_started); SLURM does not see the stop, and
    SIGCONT lets the job go on. Returns that process id.
    """
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        kinds = journal_kinds(cli, pid)
        if kinds and kinds[-1] == "trial_started":
            job_pid = next(e["pid"] for e in events(cli, pid) if e["event"] == "session_started")
            os.kill(job_pid, signal.SIGSTOP)
            while not stopped(job_pid):
                assert time.monotonic() < deadline, f"process {job_pid} did not stop"
                time.sleep(0.01)
            if journal_kinds(cli, pid)[-1] == "trial_started":  # still in that trial
                return job_pid
            os.kill(job_pid, signal.SIGCONT)  # it got past: try the next one
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError(f"{pid} was never caught in a trial: {journal_kinds(cli, pid)}")


def running_job(cluster: SlurmCluster) -> str:
    """The one running SLURM job (array task) of the test."""
    live = [j for j, state in cluster.jobs() if state == "RUNNING"]
    assert len(live) == 1, cluster.jobs()
    return live[0]


def final_state(cluster: SlurmCluster, job: str) -> str:
    """The job's state once SLURM has finished ending it: not RUNNING nor COMPLETING any
    more (its result file is written before its last lines run and slurmstepd reports)."""
    deadline = time.monotonic() + 120
    while (state := dict(cluster.jobs())[job]) in ("RUNNING", "COMPLETING") \
            and time.monotonic() < deadline:
        time.sleep(0.2)
    return state


def start(cli: SlurmCLI, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([*cli_command(), *args], cwd=cli.cwd, env=cli.env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_a_population_runs_as_slurm_jobs(slurm: SlurmCLI, one_at_a_time: CLI) -> None:
    run = slurm.run(*SLURM, "participant.seed=range(1,4)", *QUICK)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    assert "3 jobs done" in run.stderr
    # no accounting on this cluster: said once, never submitit's sacct warning per poll
    assert run.stderr.count(NO_ACCOUNTING) == 1, run.stderr[-3000:]
    assert "sacct" not in run.stderr.replace(NO_ACCOUNTING, ""), run.stderr[-3000:]
    assert sorted(p.name for p in (slurm.data / "quick").iterdir()) == ["V1", "V2", "V3"]
    for seed in (1, 2, 3):
        pid = f"V{seed}"
        assert_complete(slurm, pid)
        assert trials(slurm, pid) == trials(one_at_a_time, pid)  # byte for byte
        assert len(list((folder(slurm, pid) / "recordings").glob("*.mcap"))) == 2
    # they were SLURM array tasks, run by slurmstepd on this node
    sweep = next((slurm.cwd / "multirun").iterdir())
    tasks = sorted(p.name for p in (sweep / ".submitit").iterdir()
                   if "_" in p.name and p.name[0].isdigit())
    assert [t.split("_")[1] for t in tasks] == ["0", "1", "2"]
    assert [final_state(slurm.cluster, t) for t in tasks] == ["COMPLETED"] * 3
    for task in tasks:
        err = (sweep / ".submitit" / task / f"{task}_0_log.err").read_text()
        assert "day 2 complete" in err


def wait_for_trial(cli: SlurmCLI, pid: str, proc: subprocess.Popen[str]) -> None:
    """Until the participant's journal shows a trial in progress."""
    deadline = time.monotonic() + 120
    while (kinds := journal_kinds(cli, pid))[-1:] != ["trial_started"]:
        assert proc.poll() is None and time.monotonic() < deadline, kinds
        time.sleep(0.05)


@pytest.mark.parametrize(("scancel", "state"), [
    ([], "CANCELLED"),                 # scancel: SIGCONT, SIGTERM, SIGKILL after KillWait
    (["--signal=TERM"], "COMPLETED"),  # a preemption's first signal: the job ends itself
], ids=["scancel", "sigterm"])
def test_scancel_mid_trial_stops_safely_and_a_rerun_finishes_the_same(
        slurm: SlurmCLI, one_at_a_time: CLI, scancel: list[str], state: str) -> None:
    args = [*SLURM, "participant.seed=1", *QUICK]
    # realtime: the first trial lasts 30 s of wall clock, time enough to be cancelled in it
    proc = start(slurm, *args, "realtime=true")
    try:
        wait_for_trial(slurm, "V1", proc)
        job = running_job(slurm.cluster)
        slurm.cluster.command("scancel", *scancel, job)
        _out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err
    assert "1 of 1 job failed" in err
    line = next(x for x in err.splitlines() if x.startswith("  #0 "))
    assert "participant.seed=1 protocol=quick day=all" in line
    assert line.endswith(": exit 130: stopped safely (resumable: rerun the same command)")
    kinds = journal_kinds(slurm, "V1")
    assert kinds[-2:] == ["trial_aborted", "session_interrupted"], kinds
    assert "trial_completed" not in kinds
    assert final_state(slurm.cluster, job) == state
    # the same command (at simulator speed) resumes V1 in a new SLURM job, and ends as if
    # it had never been stopped
    run = slurm.run(*args)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "1 job done" in run.stderr
    assert_complete(slurm, "V1")
    assert trials(slurm, "V1") == trials(one_at_a_time, "V1")


def test_a_failed_job_is_listed_and_the_others_finish(slurm: SlurmCLI) -> None:
    busy = folder(slurm, "V1")
    busy.mkdir(parents=True)
    with ParticipantLock(busy):  # another process (this one) runs V1
        run = slurm.run(*SLURM, "participant.seed=1,2", *QUICK)
    assert run.returncode == 2, run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    assert "1 of 2 jobs failed" in run.stderr
    line = next(x for x in run.stderr.splitlines() if x.startswith("  #0 "))
    assert "participant.seed=1 protocol=quick day=all: exit 2: participant folder " in line
    assert f"is in use by process {os.getpid()}" in line
    assert "twice in the sweep?" in line
    assert not (busy / "journal.jsonl").exists()
    assert_complete(slurm, "V2")


def test_the_same_participant_in_two_slurm_sweeps_is_refused(slurm: SlurmCLI,
                                                              one_at_a_time: CLI) -> None:
    args = [*SLURM, "participant.seed=2", *QUICK]
    first = start(slurm, *args)
    try:
        job_pid = freeze_mid_trial(slurm, "V2", first)  # holds V2's lock, stopped in a trial
        journal = (folder(slurm, "V2") / "journal.jsonl").read_bytes()
        time.sleep(1.1)  # a sweep folder of its own (one a second)
        second = slurm.run(*args)  # another SLURM job, on the same node
        assert second.returncode == 2, second.stderr[-3000:]
        assert "Traceback" not in second.stderr
        assert "1 of 1 job failed" in second.stderr
        assert f"is in use by process {job_pid}" in second.stderr
        assert "twice in the sweep?" in second.stderr
        assert (folder(slurm, "V2") / "journal.jsonl").read_bytes() == journal  # untouched
        os.kill(job_pid, signal.SIGCONT)
        _out, err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0, err[-3000:]
    assert "1 job done" in err
    assert_complete(slurm, "V2")
    assert trials(slurm, "V2") == trials(one_at_a_time, "V2")


def test_a_job_killed_without_a_result_is_listed_and_resumes(slurm: SlurmCLI,
                                                             one_at_a_time: CLI) -> None:
    args = [*SLURM, "participant.seed=3", *QUICK]
    # the job's process dies (SIGKILL, as the OOM killer would) after its third trial:
    # submitit gets no result from it
    killed = slurm.run(*args, HILO_CRASH_AT="journal.after.trial_completed:3")
    assert killed.returncode == 1, killed.stderr[-3000:]
    assert "Traceback" not in killed.stderr
    assert "1 of 1 job failed" in killed.stderr
    line = next(x for x in killed.stderr.splitlines() if x.startswith("  #0 "))
    assert "participant.seed=3 protocol=quick day=all: exit 1: SLURM job " in line
    assert "ended without a result (state FAILED: " in line
    assert line.endswith("resumable: rerun the same command")
    assert journal_kinds(slurm, "V3").count("trial_completed") == 3
    run = slurm.run(*args)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "1 job done" in run.stderr
    assert_complete(slurm, "V3")
    assert trials(slurm, "V3") == trials(one_at_a_time, "V3")
