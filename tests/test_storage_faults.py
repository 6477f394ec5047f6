"""A data folder that cannot be written: a disk that fills mid-run, a read-only mount, no
permission, a file where a folder should be; and a device dead at start writes nothing.

Real processes on real file systems: a small tmpfs mounted as the data folder (skipped
where mounting is not permitted), an unprivileged user for "permission denied" (root
ignores permission bits). Each failure must be one line naming the path and the cause,
exit code 4 (storage), never a device fault, nothing durable lost, and a resume that ends
as an uninterrupted run once the folder is fixed.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from hilo_protocol.drivers.base import DeviceDriver
from hilo_protocol.drivers.can import CanExoskeleton
from hilo_protocol.drivers.sim import SimulatedExoskeleton
from hilo_protocol.errors import EXIT_STORAGE_ERROR, EXIT_USER_ERROR, StorageError
from hilo_protocol.recording import Recorder, Recording
from hilo_protocol.storage.journal import Journal, read_journal
from hilo_protocol.storage.lock import ParticipantLock
from tests.can_helpers import can_context, command, fake_context
from tests.conftest import CLI, Run, cli_command
from tests.fakes import FakeExoskeleton
from tests.killing import check_study
from tests.test_recording import PLAN, STEPS, make_samples

#: Day 1 of a short study for S1 (≈ 3 MB of recording, ≈ 25 kB of journal).
DAY1 = ["+participant=S1", "day=1", "protocol=quick", "protocol.optimisation.trial_s=10",
        "protocol.optimisation.discard_s=2", "protocol.validation.trial_s=10",
        "protocol.final.trial_s=10", "console=plain"]
#: A CAN device that never answers (its simulated firmware silent from the start).
DEAD_CAN = ["device=exo_h3", "device.options.simulated_firmware.faults.silent_after_s=0",
            "device.options.connect_timeout_s=0.3"]


def participant(cli: CLI) -> Path:
    return cli.participant("S1", "quick")


def snapshot(folder: Path) -> dict[str, bytes | None]:
    """Every file and folder under ``folder`` with its bytes (None for a folder)."""
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): None if p.is_dir() else p.read_bytes()
            for p in sorted(folder.rglob("*"))}


def error_line(run: Run) -> str:
    """The run's one error line (asserting there is exactly one and no traceback)."""
    assert "Traceback" not in run.stderr, run.stderr
    lines = [line for line in run.stderr.splitlines() if "error" in line.lower()]
    assert len(lines) == 1, run.stderr
    return lines[0]


def assert_storage_failure(run: Run, path: Path, cause: str) -> None:
    assert run.returncode == EXIT_STORAGE_ERROR, run.stderr
    line = error_line(run)
    assert str(path) in line and cause in line, line
    assert "device fault" not in run.stderr.lower(), run.stderr


# -- mounts -------------------------------------------------------------------------------
@pytest.fixture
def mount_tmpfs() -> Iterator[Callable[[Path, str], Path]]:
    """``mount(where, size)`` mounts a tmpfs there (skips if not permitted); unmounted after."""
    mounted: list[Path] = []

    def mount(where: Path, size: str) -> Path:
        if shutil.which("mount") is None:
            pytest.skip("no mount command")
        where.mkdir(parents=True, exist_ok=True)
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs",
                               str(where)], capture_output=True, text=True, check=False)
        if done.returncode:
            pytest.skip(f"mounting a tmpfs is not permitted here: {done.stderr.strip()}")
        mounted.append(where)
        return where

    yield mount
    for where in reversed(mounted):
        if subprocess.run(["umount", str(where)], capture_output=True, check=False).returncode:
            subprocess.run(["umount", "-l", str(where)], capture_output=True, check=False)


def remount(where: Path, options: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{options}", str(where)], check=True)


def fill(folder: Path, leave_bytes: int) -> Path:
    """A file that fills ``folder``'s file system up to ``leave_bytes`` of free space."""
    stat = os.statvfs(folder)
    filler = folder / "filler"
    with open(filler, "wb") as fh:
        fh.write(b"\0" * max(stat.f_bavail * stat.f_frsize - leave_bytes, 0))
    return filler


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """trials.csv of day 1 run without interruption."""
    cli = CLI(tmp_path_factory.mktemp("reference"))
    run = cli.run(*DAY1, "record=false")
    assert run.returncode == 0, run.stderr
    return (participant(cli) / "trials.csv").read_bytes()


# -- a disk that fills ----------------------------------------------------------------------
def test_a_recording_that_fills_the_disk_stops_safely_and_resumes(
        cli: CLI, mount_tmpfs: Callable[[Path, str], Path], reference: bytes) -> None:
    mount_tmpfs(cli.data, "1536k")  # half of the day's recording
    run = cli.run(*DAY1)
    folder = participant(cli)
    assert_storage_failure(run, folder, "no space left on device")
    events = read_journal(folder / "journal.jsonl").events
    kinds = [e["event"] for e in events]
    assert "day_completed" not in kinds and "trial_completed" in kinds
    assert "observer_failed" not in kinds  # a full disk is a storage error, said once
    stops = [e for e in events if e["event"] in ("trial_aborted", "session_interrupted")]
    assert stops and all(e["reason"].startswith("storage: cannot write ") for e in stops)
    assert "driver_error" not in (folder / "journal.jsonl").read_text()
    done = (folder / "trials.csv").read_bytes()
    assert reference.startswith(done) and done.count(b"\n") > 1  # the completed trials

    remount(cli.data, "size=16m")  # space is back
    again = cli.run(*DAY1)
    assert again.returncode == 0, again.stderr
    assert "resuming day 1" in again.stderr
    check_study(folder, reference)
    first, second = sorted((folder / "recordings").glob("*.mcap"))
    assert not Recording(first).complete and Recording(second).complete
    assert any(True for _ in Recording(first).messages())  # what was written stays readable


@pytest.mark.parametrize("leave_kb", [8, pytest.param(20, marks=pytest.mark.slow),
                                      pytest.param(32, marks=pytest.mark.slow)])
def test_a_full_disk_without_recording_keeps_the_journal_whole(
        cli: CLI, mount_tmpfs: Callable[[Path, str], Path], reference: bytes,
        leave_kb: int) -> None:
    """The write that fails is the journal's (8 kB left), the optimiser snapshot's (20 kB)
    or trials.csv's (32 kB); whichever it is, the resume ends as an uninterrupted run."""
    mount_tmpfs(cli.data, "4m")
    filler = fill(cli.data, leave_kb * 1024)
    run = cli.run(*DAY1, "record=false")
    folder = participant(cli)
    assert_storage_failure(run, folder, "no space left on device")
    events = read_journal(folder / "journal.jsonl").events  # whole: no torn or bad line
    assert "day_completed" not in [e["event"] for e in events]
    if (folder / "trials.csv").exists():
        assert reference.startswith((folder / "trials.csv").read_bytes())

    filler.unlink()
    again = cli.run(*DAY1, "record=false")
    assert again.returncode == 0, again.stderr
    check_study(folder, reference)


# -- read-only, a file in the way, no permission -----------------------------------------------
def test_a_read_only_data_folder_is_one_line_and_touches_nothing(
        cli: CLI, mount_tmpfs: Callable[[Path, str], Path]) -> None:
    mount_tmpfs(cli.data, "1m")
    folder = participant(cli)
    folder.mkdir(parents=True)
    (folder / "journal.jsonl").write_bytes(b"")
    remount(cli.data, "ro")
    before = snapshot(cli.data)
    resumed = cli.run(*DAY1)
    assert_storage_failure(resumed, folder / ".lock", "read-only file system")
    fresh = cli.run("+participant=S2", *DAY1[1:])
    assert_storage_failure(fresh, cli.participant("S2", "quick"), "read-only file system")
    assert snapshot(cli.data) == before


@pytest.mark.parametrize("in_the_way", ["quick/S1", "quick"])
def test_a_file_where_a_folder_should_be(cli: CLI, in_the_way: str) -> None:
    blocker = cli.data / in_the_way
    blocker.parent.mkdir(parents=True, exist_ok=True)
    blocker.write_text("not a folder\n")
    run = cli.run(*DAY1)
    assert_storage_failure(run, participant(cli), "a file is where a folder should be")
    if in_the_way != "quick/S1":
        assert str(blocker) in error_line(run)
    assert blocker.read_text() == "not a folder\n"


def as_nobody() -> list[str]:
    """The command prefix that runs a child as an unprivileged user (root only)."""
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        pytest.skip("root ignores permission bits and there is no setpriv to drop them")
    prefix = ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups"]
    probe = subprocess.run([*prefix, *cli_command(), "--version"], capture_output=True,
                           text=True, timeout=120, check=False, cwd="/")
    if probe.returncode != 0:  # e.g. a virtual environment inside a 0700 folder
        why = (f"the unprivileged user cannot run {cli_command()[0]}: "
               f"{probe.stderr.strip()[-300:]}")
        if os.environ.get("CI") == "true":
            pytest.fail(why)
        pytest.skip(why)
    return prefix


@pytest.fixture
def shared_folder() -> Iterator[CLI]:
    """A working folder an unprivileged user can enter (pytest's tmp_path is 0700)."""
    where = Path(tempfile.mkdtemp(prefix="hilo-storage-"))
    where.chmod(0o755)
    yield CLI(where)
    shutil.rmtree(where, ignore_errors=True)


def test_no_permission_is_one_line_and_touches_nothing(shared_folder: CLI) -> None:
    cli = shared_folder
    prefix = as_nobody()
    folder = participant(cli)
    folder.mkdir(parents=True)
    (folder / "journal.jsonl").write_bytes(b"")
    for p in (cli.data, cli.data / "quick", folder):
        p.chmod(0o555 if not prefix else 0o755)  # root owns them: read-only to nobody
    before = snapshot(cli.data)

    def run(*args: str) -> Run:
        env = cli.env(HOME=str(cli.cwd), PYTHONDONTWRITEBYTECODE="1")
        done = subprocess.run([*prefix, *cli_command(), *args], cwd=cli.cwd, env=env,
                              capture_output=True, text=True, timeout=300, check=False)
        return Run(done.returncode, done.stdout, done.stderr)

    try:
        assert_storage_failure(run(*DAY1), folder / ".lock", "permission denied")
        assert_storage_failure(run("+participant=S2", *DAY1[1:]), cli.participant("S2", "quick"),
                               "permission denied")
    finally:
        for p in (cli.data, cli.data / "quick", folder):
            p.chmod(0o755)
    assert snapshot(cli.data) == before


# -- the device first, then files -----------------------------------------------------------
@pytest.mark.parametrize("device", [
    DEAD_CAN,
    ["device=exo_h3", "device.options.interface=socketcan",
     "device.options.channel=nonexistent0"],
], ids=["never-answers", "no-such-interface"])
def test_a_device_dead_at_start_writes_nothing(cli: CLI, device: list[str]) -> None:
    run = cli.run(*DAY1, *device)
    assert run.returncode == EXIT_USER_ERROR, run.stderr
    assert "device.options" in error_line(run) or "does not answer" in error_line(run)
    assert not cli.data.exists()


def test_a_dead_device_on_resume_leaves_the_folder_as_it_was(cli: CLI) -> None:
    folder = participant(cli)
    folder.mkdir(parents=True)
    (folder / "journal.jsonl").write_bytes(b"")
    (folder / ".lock").write_text('{"pid": 1, "host": "gone"}')  # a stale holder
    before = snapshot(cli.data)
    run = cli.run(*DAY1, *DEAD_CAN)
    assert run.returncode == EXIT_USER_ERROR, run.stderr
    assert snapshot(cli.data) == before


def test_a_refused_second_process_does_not_log_a_start(cli: CLI) -> None:
    participant(cli).mkdir(parents=True)
    with ParticipantLock(participant(cli)):  # this test process holds the participant
        run = cli.run(*DAY1)
    assert run.returncode == EXIT_USER_ERROR
    assert "is in use by process" in error_line(run)
    assert "starting day" not in run.stderr, run.stderr


# -- never a device fault --------------------------------------------------------------------
@pytest.mark.parametrize("make", [
    lambda: FakeExoskeleton(fake_context()),
    lambda: SimulatedExoskeleton(fake_context(block_s=0.25)),
    lambda: CanExoskeleton(can_context(block_s=0.25)),
], ids=["fake", "sim", "can"])
def test_a_storage_error_during_a_trial_is_the_safe_state_not_a_fault(
        make: Callable[[], DeviceDriver]) -> None:
    driver = make()
    try:
        driver.start_day(1, None)
        safe_calls = getattr(driver, "safe_calls", 0)

        def on_block(_block: object) -> None:
            raise StorageError("/data/S1/recordings/d1-session01.mcap", "no space left on device")

        with pytest.raises(StorageError):
            driver.run_trial(command(1.0), on_block)
        assert not driver.faulted and driver.safety.fault is None
        if isinstance(driver, FakeExoskeleton):
            assert driver.safe_calls > safe_calls
        if isinstance(driver, CanExoskeleton):
            assert driver.firmware is not None and driver.firmware.wait_idle(1.0)
            assert not driver.firmware.enabled  # disabled: zero torque
        assert driver.run_trial(command(1.0)).completed  # no re-arm needed
    finally:
        driver.close()


# -- the writers themselves -------------------------------------------------------------------
def test_a_failed_journal_append_leaves_the_journal_whole_and_refuses_more(
        tmp_path: Path, mount_tmpfs: Callable[[Path, str], Path]) -> None:
    where = mount_tmpfs(tmp_path / "fs", "64k")
    journal = Journal(where / "journal.jsonl")
    journal.append("session_started", day=1)
    filler = fill(where, 0)
    with pytest.raises(StorageError, match=r"journal\.jsonl: no space left on device"):
        journal.append("trial_completed", day=1, pad="x" * 20000)
    with pytest.raises(StorageError):  # nothing after a lost event
        journal.append("session_interrupted", day=1)
    journal.close()
    found = read_journal(where / "journal.jsonl")
    assert [e["event"] for e in found.events] == ["session_started"]
    assert found.torn_tail == b""  # what reached the file of the lost line was cut off
    filler.unlink()
    reopened = Journal(where / "journal.jsonl")
    assert reopened.append("session_interrupted", day=1)["seq"] == 2
    reopened.close()


def test_a_recorder_on_a_full_disk_raises_once_and_keeps_what_it_wrote(
        tmp_path: Path, mount_tmpfs: Callable[[Path, str], Path]) -> None:
    where = mount_tmpfs(tmp_path / "fs", "256k")
    recorder = Recorder(where / "d1-session01.mcap", config_yaml="participant: {id: S1}\n",
                        plan=PLAN, participant="S1", study="quick", day=1,
                        compression="none", pace_s=0.0)  # a chunk per second of samples
    recorder.on_event({"seq": 1, "event": "trial_started", "step": STEPS[0].id, "attempt": 1})
    block = make_samples(1, 20.0, np.array([[100.0, 100.0], [0.0, 0.0]]))
    with pytest.raises(StorageError, match=r"d1-session01\.mcap: no space left on device"):
        for _ in range(100):
            recorder.on_samples(STEPS[0], block)
    recorder.on_samples(STEPS[0], block)  # stopped: nothing more, no second error
    recorder.on_event({"seq": 2, "event": "trial_aborted", "step": STEPS[0].id})
    recorder.close()
    topics = {m.topic for m in Recording(recorder.path).messages()}
    assert {"/config", "/plan", "/joint_samples"} <= topics


def test_lock_discard_leaves_the_lock_file_as_found(tmp_path: Path) -> None:
    fresh = ParticipantLock(tmp_path)
    fresh.acquire()
    fresh.release(discard=True)
    assert not (tmp_path / ".lock").exists()
    (tmp_path / ".lock").write_bytes(b'{"pid": 1}')
    found = ParticipantLock(tmp_path)
    found.acquire()
    assert found.previous_holder == {"pid": 1}
    found.release(discard=True)
    assert (tmp_path / ".lock").read_bytes() == b'{"pid": 1}'
    kept = ParticipantLock(tmp_path)
    kept.acquire()
    kept.release()  # a clean release removes the file (issue 17, item 12)
    assert not (tmp_path / ".lock").exists()
