"""The CAN host loop in a process of its own (``isolation``, docs/can.md §10).

Real processes throughout: the loop's and the simulated device's are spawned, and the
kill tests kill them (and an engine) with SIGKILL. Nothing here asserts wall time: the
firmware's reaction is counted in its own periods.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from hilo_protocol.config.load import register_shipped_groups, validate
from hilo_protocol.core_types import SampleBlock
from hilo_protocol.drivers.can.driver import CanExoskeleton
from hilo_protocol.drivers.can.firmware import COMMAND_TIMEOUT, HOST_HEARTBEAT_TIMEOUT
from hilo_protocol.drivers.can.isolated import IsolatedCan
from hilo_protocol.drivers.can.process import LOOP_PROCESS_NAME, loop_main
from hilo_protocol.drivers.can.realtime import apply_realtime
from hilo_protocol.drivers.can.ring import SampleRing
from hilo_protocol.drivers.safety import FaultKind
from hilo_protocol.engine.operator import AutoOperator, Command
from hilo_protocol.engine.session import run_session
from hilo_protocol.errors import UserError
from hilo_protocol.storage.journal import read_journal
from tests.can_helpers import PATIENT_LIMITS, can_context, command
from tests.conftest import CLI

ROOT = Path(__file__).resolve().parents[1]


def refusing_loop_main(*args: Any) -> None:
    """The loop's process where real-time scheduling is refused (as without privilege)."""
    def refuse(*_: Any) -> None:
        raise PermissionError(1, "Operation not permitted")

    os.sched_setscheduler = refuse  # type: ignore[assignment]
    loop_main(*args)


def wait_for(predicate: Any, what: str, timeout: float = 120.0) -> None:
    """A hang guard, not a timing assertion."""
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"never happened: {what}")
        time.sleep(0.02)


def comm(pid: int) -> str:
    return Path(f"/proc/{pid}/comm").read_text().strip()


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(") ")[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


# -- the bounded path ---------------------------------------------------------------------
def block(n: int, start: int = 0) -> SampleBlock:
    t = np.arange(start, start + n, dtype=float)
    q = np.broadcast_to(t[:, None, None], (n, 2, 2)).copy()
    return SampleBlock(t, q, q + 1, q + 2, q + 3, t / 1e6)


def test_the_ring_hands_samples_over_in_order_and_drops_beyond_its_bound() -> None:
    ring = SampleRing.create(16)
    producer = SampleRing.attach(ring.path, 16)
    try:
        assert ring.take() is None
        assert producer.put(block(10)) == 0
        got = ring.take()
        assert got is not None and np.array_equal(got.time_s, np.arange(10.0))
        assert np.array_equal(got.torque[:, 1, 0], np.arange(10.0) + 3)
        assert producer.put(block(10, 10)) == 0  # wraps round
        assert producer.put(block(10, 20)) == 4  # nobody took: 6 fit, 4 dropped
        assert ring.dropped == 4
        got = ring.take()
        assert got is not None and np.array_equal(got.time_s, np.arange(10.0, 26.0))
    finally:
        producer.close()
        ring.close()
    assert not Path(ring.path).exists()


# -- real-time settings ---------------------------------------------------------------------
def test_a_refused_real_time_scheduling_is_reported_not_raised(monkeypatch: pytest.MonkeyPatch
                                                               ) -> None:
    def refuse(*_: Any) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    report = apply_realtime(80, None, lock=False)
    assert not report.realtime and report.scheduling == "normal"
    assert report.refused is not None and report.refused.startswith("EPERM")


def test_a_trial_runs_in_the_loops_own_real_time_process(caplog: pytest.LogCaptureFixture
                                                          ) -> None:
    driver = CanExoskeleton.create(can_context(realtime=True, patient=True))
    try:
        assert isinstance(driver, IsolatedCan)
        pid = driver.loop_pid
        assert pid != os.getpid() and comm(pid) == LOOP_PROCESS_NAME
        if os.geteuid() == 0:  # root: granted (elsewhere it may be refused: next test)
            assert driver.report["scheduling"] == "SCHED_FIFO 80"
            assert os.sched_getscheduler(pid) == os.SCHED_FIFO
            assert driver.take_notices() == []
        driver.start_day(1, None)
        blocks: list[SampleBlock] = []
        result = driver.run_trial(command(1.0, k=200.0), blocks.append)
        assert result.completed, result.fault
        d = result.diagnostics
        # in real time a starved simulated firmware (it is a thread of this busy test
        # process) loses ticks: every tick is a sample, lost or skipped, never two
        n = len(result.samples)
        assert n == d["ticks"] and n + d["lost_ticks"] + d["skipped_ticks"] == 100
        assert n > 0 and sum(len(b) for b in blocks) == n
        assert np.array_equal(SampleBlock.concatenate(blocks).torque, result.samples.torque)
        assert d["isolation"] == "process" and d["dropped_samples"] == 0
        assert d["pacing"] == "realtime"
        # the device streamed while the loop's process started: none of those frames is
        # taken for the trial's (they were half a second old, the trial ended early in
        # wall time and the device's command timeout tripped)
        assert d["stale_frames"] == 0
    finally:
        driver.close()
    assert not alive(pid)


def test_the_loops_own_process_is_for_real_time() -> None:
    ctx = can_context(isolation="process")  # lock-step: its timeouts in device periods
    with pytest.raises(UserError, match="isolation: process is for real time"):
        CanExoskeleton.create(ctx)
    in_thread = CanExoskeleton.create(can_context())  # auto: a thread in lock-step
    try:
        assert isinstance(in_thread, CanExoskeleton)
    finally:
        in_thread.close()


@pytest.mark.alone
@pytest.mark.slow  # a real-time trial: once in CI, every core saturated, the firmware's
# command timeout tripped (COMMAND_TIMEOUT, patient timeouts); passed when rerun
def test_ctrl_c_to_the_process_group_leaves_the_loop_to_the_engine() -> None:
    driver = IsolatedCan(can_context(realtime=True, patient=True))
    try:
        os.kill(driver.loop_pid, signal.SIGINT)  # as a terminal's Ctrl-C reaches it
        os.kill(driver.firmware.pid, signal.SIGTERM)  # type: ignore[union-attr]
        driver.start_day(1, None)
        assert driver.run_trial(command(0.5)).completed and not driver.faulted
    finally:
        driver.close()


def test_without_real_time_scheduling_it_runs_anyway_and_says_so_once(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(IsolatedCan, "loop_target", staticmethod(refusing_loop_main))
    with caplog.at_level(logging.WARNING):
        driver = IsolatedCan(can_context(realtime=True, patient=True))
    try:
        assert os.sched_getscheduler(driver.loop_pid) == os.SCHED_OTHER
        notices = driver.take_notices()
        assert [notice.kind for notice in notices] == ["realtime_refused"]
        assert notices[0].reason.startswith("EPERM")
        assert notices[0].pid == driver.loop_pid
        assert driver.take_notices() == []  # once
        warned = [r for r in caplog.records if "WITHOUT real-time scheduling" in r.message]
        assert len(warned) == 1
        driver.start_day(1, None)
        result = driver.run_trial(command(0.5))
        assert result.completed and result.diagnostics["scheduling"] == "normal"
    finally:
        driver.close()


class StopAtOnce(AutoOperator):
    """Stops the session before its first step (the journal's start is what is tested)."""

    def poll(self) -> Command | None:
        return Command.stop


@pytest.mark.alone
@pytest.mark.slow  # under a saturating load it fails about 1 run in 7, patient timeouts
# or not: the journal then holds no realtime_refused, and the driver logged no refusal
# (its loop, refused real time, stalled > 0.5 s): not understood yet
def test_the_session_journals_a_refused_real_time_scheduling_once(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(IsolatedCan, "loop_target", staticmethod(refusing_loop_main))
    # In real time without real-time scheduling, a saturated machine (CI) can stall the
    # loop or the device past the shipped 0.1-0.5 s wall-clock timeouts before the
    # session has journaled anything; patient timeouts keep this about the notice.
    patient = [f"device.limits.{k}={v}" for k, v in PATIENT_LIMITS.items()]
    patient += ["device.options.heartbeat_timeout_s=5", "device.options.connect_timeout_s=30",
                "device.options.simulated_firmware.host_heartbeat_timeout_s=5",
                "device.options.simulated_firmware.command_timeout_s=1"]
    register_shipped_groups()
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["+participant=S1", "protocol=quick",
                                           "device=exo_h3", "realtime=true",
                                           f"data_dir={tmp_path}", "console=plain",
                                           *patient])
    run_session(validate(cfg, []), operator=StopAtOnce())
    events = [e["event"] for e in read_journal(tmp_path / "quick" / "S1" /
                                                "journal.jsonl").events]
    assert events.count("realtime_refused") == 1, events
    assert events.index("realtime_refused") == events.index("session_started") + 1


# -- kill -9 --------------------------------------------------------------------------------
def test_killing_the_loops_process_is_a_fault_the_device_meets_and_the_day_resumes() -> None:
    ctx = can_context(realtime=True, patient=True)
    driver = IsolatedCan(ctx)
    results: list[Any] = []
    try:
        driver.start_day(1, None)
        blocks: list[SampleBlock] = []
        trial = threading.Thread(target=lambda: results.append(
            driver.run_trial(command(60.0, k=200.0), blocks.append)))
        trial.start()
        wait_for(lambda: blocks, "a block of samples")
        assert driver.firmware is not None
        os.kill(driver.loop_pid, signal.SIGKILL)
        trial.join(120.0)
        result = results[0]
        assert not result.completed and "loop_crashed" in (result.fault or "")
        assert driver.faulted and driver.safety.fault.kind == FaultKind.loop_crashed
        # the device, commanded no more, went to its safe state by its own timeout
        wait_for(lambda: driver.firmware.call("status")["fault_code"] is not None,
                 "the firmware latched a fault")
        status = driver.firmware.call("status")
        assert status["fault_code"] in (COMMAND_TIMEOUT, HOST_HEARTBEAT_TIMEOUT)
        assert status["command"] == [0.0] * 4
        silent = status["latched_tick"] - max(status["last_command_tick"])
        assert silent <= status["timeout_ticks"] + 1  # its watchdog time, in its periods
        state = driver.state()
    finally:
        driver.close()
    # the rerun: what is tested is that it runs, not how fast — under CI's saturation a
    # 1 s gap in the commands once tripped the firmware's (patient) command timeout
    again = IsolatedCan(can_context(
        realtime=True, patient=True, heartbeat_timeout_s=10.0,
        limit_overrides={"state_timeout_s": 10.0, "loop_timeout_s": 2.0},
        simulated_firmware={"command_timeout_s": 5.0, "host_heartbeat_timeout_s": 10.0}))
    try:
        again.start_day(1, state)
        assert again.run_trial(command(0.5)).completed
    finally:
        again.close()


ENGINE = """
import sys, time
sys.path.insert(0, {root!r})
from tests.can_helpers import PATIENT_LIMITS, can_context, command
from tests.conftest import CLI
from hilo_protocol.drivers.can.isolated import IsolatedCan

if __name__ == "__main__":
    driver = IsolatedCan(can_context(realtime=True, patient=True))
    driver.start_day(1, None)
    def told(block):
        print("samples", driver.loop_pid, driver.firmware.pid, flush=True)
    driver.run_trial(command(120.0, k=200.0), told)
"""


def test_killing_the_engine_makes_the_loop_command_the_safe_state(tmp_path: Path) -> None:
    script = tmp_path / "engine.py"
    script.write_text(ENGINE.format(root=str(ROOT)))
    engine = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        assert engine.stdout is not None and engine.stderr is not None
        line = engine.stdout.readline()
        assert line.startswith("samples"), engine.stderr.read()[-3000:]
        loop_pid, device_pid = (int(x) for x in line.split()[1:])
        engine.kill()
        engine.wait(60)
        # the loop and the device (children of the engine) write to its stderr: read it
        # to the end, i.e. until both have exited
        err = engine.stderr.read()
    finally:
        if engine.poll() is None:
            engine.kill()
            engine.wait(60)
        for stream in (engine.stdout, engine.stderr):
            if stream is not None:
                stream.close()
    assert "the engine process is gone: commanding the safe state" in err, err[-3000:]
    assert "simulated firmware disabled by the host" in err, err[-3000:]
    assert "latched fault" not in err  # the host's safe state came first, not a timeout
    assert not alive(loop_pid) and not alive(device_pid)


def children_named(parent: int, name: str) -> list[int]:
    """Processes of ``parent`` whose /proc comm is ``name``."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            comm_, rest = stat[stat.index("(") + 1:stat.rindex(")")], stat[stat.rindex(")") + 2:]
            if comm_ == name and int(rest.split()[1]) == parent:
                found.append(int(entry.name))
    return found


SHORT_REALTIME = ["+participant=S1", "device=exo_h3", "realtime=true", "protocol=quick",
                  "console=plain", "protocol.familiarisation.duration_s=3",
                  "protocol.familiarisation.break_after_s=1", "protocol.optimisation.break_s=1",
                  *(f"protocol.{p}.{k}" for p in ("optimisation", "validation", "final")
                    for k in ("trial_s=3", "discard_s=1"))]


@pytest.mark.alone
@pytest.mark.slow
def test_a_session_whose_loop_process_is_killed_stops_safely_and_resumes(cli: CLI) -> None:
    proc = cli.popen(*SHORT_REALTIME)
    try:
        journal = cli.participant("S1", "quick") / "journal.jsonl"
        wait_for(lambda: journal.exists() and "trial_started" in journal.read_text(),
                 "the first trial", timeout=300)
        loops = children_named(proc.pid, LOOP_PROCESS_NAME)
        assert len(loops) == 1
        os.kill(loops[0], signal.SIGKILL)
        _out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 3, err[-3000:]  # a device fault, the device safe
    events = read_journal(journal).events
    assert events[-1]["event"] == "session_interrupted" and "loop_crashed" in events[-1]["reason"]
    run = cli.run(*SHORT_REALTIME, timeout=900)  # the rerun resumes the day
    assert run.returncode == 0, run.stderr[-3000:]
    events = read_journal(journal).events
    assert events[-1]["event"] == "session_ended"
    assert sum(e["event"] == "trial_completed" for e in events) == 20
