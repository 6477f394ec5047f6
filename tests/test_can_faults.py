"""Fault injection on the virtual bus: each fault ends in its documented state in time.

The documented outcomes are the table in docs/can.md ("Faults and what follows"). Lost,
delayed and duplicated frames are counted and the trial completes; a silent device, bus
errors, an exception or a stall in the host loop, an emergency stop, the device's own
command timeout and a lost heartbeat end in the safe state with the fault latched.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import can
import numpy as np
import pytest

from hilo_protocol.drivers.can.driver import CanExoskeleton
from hilo_protocol.drivers.can.loop import HostLoop
from hilo_protocol.drivers.can.options import FirmwareFaults
from hilo_protocol.drivers.safety import Fault, FaultKind
from hilo_protocol.errors import DeviceFault, UserError
from tests.can_helpers import BusMonitor, can_context, command


class Rig:
    """A CAN driver with its simulated firmware, faults heard with their time."""

    def __init__(self, realtime: bool = True, **options: Any) -> None:
        self.ctx = can_context(realtime=realtime, **options)
        self.driver = CanExoskeleton(self.ctx)
        self.driver.start_day(1, None)
        self.faults: list[tuple[float, Fault]] = []
        self.driver.add_fault_listener(lambda f: self.faults.append((time.perf_counter(), f)))
        assert self.driver.firmware is not None
        self.firmware = self.driver.firmware

    def inject(self, **faults: Any) -> None:
        self.firmware.set_faults(FirmwareFaults(**faults))

    def first_fault(self) -> tuple[float, Fault]:
        assert self.faults, "no fault latched"
        return self.faults[0]

    def close(self) -> None:
        self.driver.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def assert_within_limits(r: Rig) -> None:
    assert r.firmware.stats["over_limit"] == 0
    assert r.firmware.max_command <= r.ctx.limits.max_torque + 1e-9


# -- frames lost, late, twice: counted, the trial completes -------------------------------
@pytest.mark.parametrize("drop", [0.01, 0.05, 0.20])
@pytest.mark.parametrize("realtime", [True, False])
def test_dropped_frames_are_counted_and_the_trial_completes(drop: float, realtime: bool
                                                            ) -> None:
    r = Rig(realtime=realtime, lockstep_wait_s=0.002)
    try:
        r.inject(drop=drop, drop_commands=drop, seed=3)
        result = r.driver.run_trial(command(2.0))
        d = result.diagnostics
        assert result.completed, result.fault
        missing = d["incomplete_ticks"] + d["lost_ticks"]
        assert missing > 0 and d["ticks"] + d["lost_ticks"] + d["skipped_ticks"] == 200
        assert r.firmware.stats["dropped"] > 0 and r.firmware.stats["dropped_received"] > 0
        assert_within_limits(r)
    finally:
        r.close()


def test_delayed_frames_are_late_and_the_trial_completes(rig: Rig) -> None:
    rig.inject(delay=0.05, delay_s=0.025, seed=4)
    result = rig.driver.run_trial(command(2.0))
    assert result.completed, result.fault
    assert result.diagnostics["late_frames"] > 0 and rig.firmware.stats["delayed"] > 0


def test_frames_delayed_past_the_state_timeout_end_in_the_safe_state(rig: Rig) -> None:
    start = time.perf_counter()
    rig.inject(delay=1.0, delay_s=0.3)
    result = rig.driver.run_trial(command(5.0))
    at, fault = rig.first_fault()
    assert not result.completed and fault.kind == FaultKind.joint_state_timeout
    assert at - start < rig.ctx.limits.state_timeout_s + 0.05


def test_the_device_refuses_commands_answering_stale_states() -> None:
    r = Rig(limit_overrides={"state_timeout_s": 1.0})  # the host tolerates the delay ...
    try:
        r.inject(delay=1.0, delay_s=0.3)
        start = time.perf_counter()
        result = r.driver.run_trial(command(5.0))
        at, fault = r.first_fault()  # ... the device's own command timeout does not
        assert not result.completed and fault.kind == FaultKind.device_fault
        assert "COMMAND_TIMEOUT" in fault.message and at - start < 1.0
        assert r.firmware.stats["stale_commands"] > 0
    finally:
        r.close()


def test_duplicated_frames_are_counted_once(rig: Rig) -> None:
    rig.inject(duplicate=0.2, seed=5)
    result = rig.driver.run_trial(command(2.0))
    assert result.completed and result.diagnostics["duplicate_frames"] > 0
    assert result.diagnostics["ticks"] == 200 and len(result.samples) == 200


# -- the device says nothing ---------------------------------------------------------------
@pytest.mark.parametrize("realtime", [True, False])
def test_a_silent_device_is_a_fault_within_the_state_timeout(realtime: bool) -> None:
    r = Rig(realtime=realtime)
    try:
        r.inject(silent_after_s=0.5)
        result = r.driver.run_trial(command(30.0))
        at, fault = r.first_fault()
        assert not result.completed and fault.kind == FaultKind.joint_state_timeout
        assert r.firmware.silent_since is not None
        delay = at - r.firmware.silent_since
        assert r.ctx.limits.state_timeout_s - 0.02 < delay < r.ctx.limits.state_timeout_s + 0.03
        assert r.driver.faulted and not r.firmware.enabled  # the safe state reached it
        refused = r.driver.run_trial(command(1.0))
        assert not refused.completed and "re-arm" in (refused.fault or "")
    finally:
        r.close()


def test_a_device_silent_between_trials_loses_its_heartbeat(rig: Rig) -> None:
    rig.inject(silent_after_s=0.0)
    time.sleep(rig.driver.options.heartbeat_timeout_s + 0.1)
    _, fault = rig.first_fault()
    assert fault.kind == FaultKind.heartbeat_timeout
    assert not rig.driver.run_trial(command(1.0)).completed


def test_a_device_that_never_answers_is_one_clear_error() -> None:
    ctx = can_context(connect_timeout_s=0.2, simulated_firmware={"faults": {
        "silent_after_s": 0.0}})
    with pytest.raises(UserError, match=r"does not answer on python-can interface 'virtual'"):
        CanExoskeleton(ctx)


# -- bus errors ------------------------------------------------------------------------------
def test_a_burst_of_error_frames_is_a_bus_error(rig: Rig) -> None:
    rig.inject(error_frames=0.5, seed=6)
    result = rig.driver.run_trial(command(5.0))
    _, fault = rig.first_fault()
    assert not result.completed and fault.kind == FaultKind.bus_error
    assert result.diagnostics["error_frames"] > rig.driver.options.error_frame_limit


def test_a_failed_send_is_a_bus_error_and_the_safe_state(rig: Rig, monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    real_send = rig.driver.bus.send
    calls = {"n": 0}

    def flaky(msg: can.Message, timeout: float | None = None) -> None:
        calls["n"] += 1
        if calls["n"] == 300:
            raise can.CanOperationError("transmit buffer full")
        real_send(msg, timeout)

    monkeypatch.setattr(rig.driver.bus, "send", flaky)
    result = rig.driver.run_trial(command(3.0))
    _, fault = rig.first_fault()
    assert not result.completed and fault.kind == FaultKind.bus_error
    time.sleep(0.05)
    assert not rig.firmware.enabled  # the safe state's frames went out after the failure


# -- the host loop itself ------------------------------------------------------------------
def test_an_exception_in_the_host_loop_is_a_fault_not_silence(rig: Rig,
                                                               monkeypatch: pytest.MonkeyPatch
                                                               ) -> None:
    original = HostLoop.process
    raised: list[float] = []

    def process(self: HostLoop, run: Any, tick: Any) -> None:
        if tick.index == 50:
            raised.append(time.perf_counter())
            raise ZeroDivisionError("bug in a listener")
        original(self, run, tick)

    monkeypatch.setattr(HostLoop, "process", process)
    result = rig.driver.run_trial(command(5.0))
    at, fault = rig.first_fault()
    assert not result.completed and fault.kind == FaultKind.loop_crashed
    assert "ZeroDivisionError" in fault.message and at - raised[0] < 0.01
    time.sleep(0.05)
    assert not rig.firmware.enabled and not rig.driver.loop.thread.is_alive()


def test_a_stalled_host_loop_is_caught_by_the_watchdog(rig: Rig,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    original = HostLoop.process
    stalled: list[float] = []

    def process(self: HostLoop, run: Any, tick: Any) -> None:
        if tick.index == 50 and not stalled:
            stalled.append(time.perf_counter())
            time.sleep(0.5)
        original(self, run, tick)

    monkeypatch.setattr(HostLoop, "process", process)
    seen_disabled: list[bool] = []
    timer = threading.Timer(0.5 + 0.3, lambda: seen_disabled.append(not rig.firmware.enabled))
    timer.start()  # while the loop still sleeps, the device must already be disabled
    result = rig.driver.run_trial(command(5.0))
    timer.join()
    at, fault = rig.first_fault()
    assert not result.completed and fault.kind == FaultKind.loop_stalled
    assert at - stalled[0] < rig.ctx.limits.loop_timeout_s + 0.03
    assert seen_disabled == [True]


# -- emergency stops and the device's own protections -------------------------------------
def test_the_device_emergency_stop_latches_until_released_and_re_armed(rig: Rig) -> None:
    timer = threading.Timer(0.3, rig.firmware.press_estop)
    timer.start()
    result = rig.driver.run_trial(command(5.0))
    timer.join()
    _, fault = rig.first_fault()
    assert not result.completed and fault.kind == FaultKind.emergency_stop
    assert fault.source == "device"
    with pytest.raises(DeviceFault, match="emergency-stop button"):
        rig.driver.arm()  # the button is still pressed
    assert rig.driver.faulted
    rig.firmware.release_estop()
    rig.driver.arm()
    assert rig.driver.run_trial(command(0.5)).completed


def test_the_device_times_out_when_commands_stop(rig: Rig, monkeypatch: pytest.MonkeyPatch
                                                 ) -> None:
    original = CanExoskeleton.send_commands

    def send_commands(self: CanExoskeleton, frames: Any, run: Any) -> bool:
        if run.counts["ticks"] < 50:
            return original(self, frames, run)
        return True  # the loop believes it sent them

    monitor = BusMonitor(rig.driver.options.channel)
    monkeypatch.setattr(CanExoskeleton, "send_commands", send_commands)
    try:
        result = rig.driver.run_trial(command(5.0))
        _, fault = rig.first_fault()
        assert not result.completed and fault.kind == FaultKind.device_fault
        assert "COMMAND_TIMEOUT" in fault.message
        # in device periods, as a logger on the bus sees it: the device waited exactly its
        # command timeout after the last command it received, then latched the fault
        seen = monitor.poll()
        latched = next(s.index for s in seen if s.message == "Fault")
        assert seen[latched].signals["Code"] == 1  # COMMAND_TIMEOUT
        last = max(s.index for s in seen[:latched] if s.message == "TorqueCommand")
        periods = {s.signals["Counter"] for s in seen[last:latched] if s.message == "JointState"}
        timeout = rig.driver.options.simulated_firmware.command_timeout_s
        assert len(periods) == round(timeout * rig.ctx.rate_hz)
    finally:
        monitor.close()


def test_a_device_that_does_not_enable_is_a_fault(rig: Rig) -> None:
    rig.inject(drop_commands=1.0)  # it never hears Control(Enable=1)
    start = time.perf_counter()
    result = rig.driver.run_trial(command(5.0))
    at, fault = rig.first_fault()
    assert not result.completed and fault.kind == FaultKind.device_fault
    assert "did not enable" in fault.message and at - start < 0.2


def test_the_device_times_out_without_a_host_heartbeat() -> None:
    r = Rig(messages={"host_heartbeat": None})
    try:
        result = r.driver.run_trial(command(5.0))
        _, fault = r.first_fault()
        assert not result.completed and "HOST_HEARTBEAT_TIMEOUT" in fault.message
        assert np.all(r.firmware.command == 0)
    finally:
        r.close()
