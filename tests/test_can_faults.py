"""Fault injection on the virtual bus: each fault ends in its documented state in time.

The documented outcomes are the table in docs/can.md ("Faults and what follows"). Lost,
delayed and duplicated frames are counted and the trial completes; a silent device, bus
errors, an exception or a stall in the host loop, an emergency stop, the device's own
command timeout and a lost heartbeat end in the safe state with the fault latched.

Load. The default tests do not depend on the machine's speed: in lock-step every timeout
counts device periods, and they assert counts of periods and frames (a logger on the bus
sees them); in real time they use :data:`~tests.can_helpers.PATIENT_LIMITS` unless a
timeout is what they test, and then they wait for its fault rather than for a time. The
real-time guarantees in seconds (a fault within its timeout + 10 ms) are the ``slow``
variants, run by CI on its own and measured by bench/bench_can_loop.py.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator
from typing import Any

import can
import numpy as np
import pytest

from hilo_protocol.drivers.can.driver import CanExoskeleton
from hilo_protocol.drivers.can.firmware import SimulatedFirmware
from hilo_protocol.drivers.can.loop import HostLoop
from hilo_protocol.drivers.can.options import FirmwareFaults
from hilo_protocol.drivers.safety import Fault, FaultKind
from hilo_protocol.errors import DeviceFault, UserError
from tests.can_helpers import BusMonitor, can_context, command

#: A hang guard (seconds): a test waiting for an event fails after this, never a deadline.
HANG_S = 10.0
#: Pacings of a test whose real-time variant asserts a time in seconds (CI's slow stage).
PACINGS = [pytest.param(False, id="lockstep"),
           pytest.param(True, id="realtime", marks=[pytest.mark.slow, pytest.mark.alone])]


class Rig:
    """A CAN driver with its simulated firmware, faults heard with their time.

    In real time it is ``patient`` (timeouts a busy machine does not reach) unless told.
    """

    def __init__(self, realtime: bool = True, patient: bool | None = None, **options: Any
                 ) -> None:
        self.ctx = can_context(realtime=realtime,
                               patient=realtime if patient is None else patient, **options)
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

    def wait_fault(self) -> Fault:
        """The first fault, once one is latched (a hang guard, not a deadline)."""
        end = time.monotonic() + HANG_S
        while not self.faults and time.monotonic() < end:
            time.sleep(0.01)
        return self.first_fault()[1]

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
        if realtime:  # the tick goes on without the missing frames
            assert d["incomplete_ticks"] + d["lost_ticks"] > 0
        else:  # lock-step asks for them again: every tick complete, whatever the timing
            assert d["resyncs"] > 0 and d["incomplete_ticks"] == 0
        assert d["ticks"] + d["lost_ticks"] + d["skipped_ticks"] == 200
        assert r.firmware.stats["dropped"] > 0 and r.firmware.stats["dropped_received"] > 0
        assert_within_limits(r)
    finally:
        r.close()


def test_delayed_frames_are_late_and_the_trial_completes(rig: Rig) -> None:
    rig.inject(delay=0.05, delay_s=0.025, seed=4)
    result = rig.driver.run_trial(command(2.0))
    assert result.completed, result.fault
    assert result.diagnostics["late_frames"] > 0 and rig.firmware.stats["delayed"] > 0


@pytest.mark.alone
@pytest.mark.slow
def test_frames_delayed_past_the_state_timeout_end_in_the_safe_state() -> None:
    r = Rig(patient=False)
    try:
        start = time.perf_counter()
        r.inject(delay=1.0, delay_s=0.3)
        result = r.driver.run_trial(command(5.0))
        at, fault = r.first_fault()
        assert not result.completed and fault.kind == FaultKind.joint_state_timeout
        assert at - start < r.ctx.limits.state_timeout_s + 0.05
    finally:
        r.close()


@pytest.mark.alone
@pytest.mark.slow
def test_the_device_refuses_commands_answering_stale_states() -> None:
    r = Rig(patient=False, limit_overrides={"state_timeout_s": 1.0})  # the host tolerates ...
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
def test_a_silent_device_is_a_fault_after_the_state_timeout_in_device_periods() -> None:
    r = Rig(realtime=False)
    monitor = BusMonitor(r.driver.options.channel)
    try:
        r.inject(silent_after_s=0.5)
        result = r.driver.run_trial(command(30.0))
        _, fault = r.first_fault()
        assert not result.completed and fault.kind == FaultKind.joint_state_timeout
        assert "of device time" in fault.message
        assert r.driver.faulted and r.firmware.wait_idle(HANG_S)  # the safe state reached it
        # as a logger on the bus sees it: after the last joint state, the host asked for
        # exactly the periods of the state timeout (plus the one that went unanswered
        # first), then sent the safe state
        seen = monitor.poll()
        first_safe = next(s.index for s in seen if s.message == "TorqueCommand"
                          and s.is_safe_state)
        last_state = max(s.index for s in seen[:first_safe] if s.message == "JointState")
        asked = [s for s in seen[last_state:first_safe] if s.message == "Sync"]
        assert len(asked) == round(r.ctx.limits.state_timeout_s * r.ctx.rate_hz) + 1
        refused = r.driver.run_trial(command(1.0))
        assert not refused.completed and "re-arm" in (refused.fault or "")
    finally:
        monitor.close()
        r.close()


@pytest.mark.alone
@pytest.mark.slow
def test_a_silent_device_is_a_fault_within_the_state_timeout() -> None:
    r = Rig(realtime=True, patient=False)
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


def test_a_device_silent_between_trials_loses_its_heartbeat() -> None:
    r = Rig(realtime=True, heartbeat_timeout_s=0.5)  # wall time: nothing else counts here
    try:
        r.inject(silent_after_s=0.0)
        fault = r.wait_fault()
        assert fault.kind == FaultKind.heartbeat_timeout
        assert not r.driver.run_trial(command(1.0)).completed
    finally:
        r.close()


@pytest.mark.alone
@pytest.mark.slow
def test_a_device_silent_between_trials_loses_its_heartbeat_in_time() -> None:
    r = Rig(realtime=True, patient=False)
    try:
        r.inject(silent_after_s=0.0)
        time.sleep(r.driver.options.heartbeat_timeout_s + 0.1)
        _, fault = r.first_fault()
        assert fault.kind == FaultKind.heartbeat_timeout
    finally:
        r.close()


def test_a_device_that_never_answers_is_one_clear_error() -> None:
    ctx = can_context(connect_timeout_s=0.2, simulated_firmware={"faults": {
        "silent_after_s": 0.0}})
    with pytest.raises(UserError, match=r"does not answer on python-can interface 'virtual'"):
        CanExoskeleton(ctx)


# -- bus errors ------------------------------------------------------------------------------
@pytest.mark.parametrize("realtime", [False, True], ids=["lockstep", "realtime"])
def test_a_burst_of_error_frames_is_a_bus_error(realtime: bool) -> None:
    r = Rig(realtime=realtime)  # (lock-step: error frames per second of device time)
    try:
        r.inject(error_frames=0.5, seed=6)
        result = r.driver.run_trial(command(5.0))
        _, fault = r.first_fault()
        assert not result.completed and fault.kind == FaultKind.bus_error
        # more than the limit within one second (real time: some may have come before the
        # trial began, so the trial's own count can be lower on a busy machine)
        within = int(re.match(r"(\d+) error frames within 1 s", fault.message).group(1))
        assert within > r.driver.options.error_frame_limit, fault.message
        assert result.diagnostics["error_frames"] > 0
    finally:
        r.close()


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
    assert rig.firmware.wait_idle(HANG_S)  # the safe state's frames went out after the failure
    assert not rig.firmware.enabled


# -- the host loop itself ------------------------------------------------------------------
@pytest.mark.parametrize("realtime", PACINGS)
def test_an_exception_in_the_host_loop_is_a_fault_not_silence(realtime: bool,
                                                               monkeypatch: pytest.MonkeyPatch
                                                               ) -> None:
    original = HostLoop.process
    raised: list[float] = []
    faulted_before: list[bool] = []

    def process(self: HostLoop, run: Any, tick: Any) -> None:
        if tick.index == 50:
            raised.append(time.perf_counter())
            raise ZeroDivisionError("bug in a listener")
        original(self, run, tick)

    monkeypatch.setattr(HostLoop, "process", process)
    r = Rig(realtime=realtime, patient=False)
    try:
        r.driver.add_fault_listener(lambda f: faulted_before.append(
            r.driver.loop.thread is threading.current_thread()))
        result = r.driver.run_trial(command(5.0))
        at, fault = r.first_fault()
        assert not result.completed and fault.kind == FaultKind.loop_crashed
        assert "ZeroDivisionError" in fault.message
        assert faulted_before[0]  # latched by the loop's own thread as it fell, not later
        if realtime:
            assert at - raised[0] < 0.01
        r.driver.loop.thread.join(HANG_S)
        assert r.firmware.wait_idle(HANG_S)
        assert not r.firmware.enabled and not r.driver.loop.thread.is_alive()
    finally:
        r.close()


@pytest.mark.alone
@pytest.mark.slow
def test_a_stalled_host_loop_is_caught_by_the_watchdog_in_time(
        monkeypatch: pytest.MonkeyPatch) -> None:
    rig = Rig(realtime=True, patient=False)
    try:
        _stalled_loop_in_time(rig, monkeypatch)
    finally:
        rig.close()


def _stalled_loop_in_time(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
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
@pytest.mark.parametrize("realtime", [False, True], ids=["lockstep", "realtime"])
def test_the_device_emergency_stop_latches_until_released_and_re_armed(realtime: bool
                                                                       ) -> None:
    r = Rig(realtime=realtime)
    try:
        _estop_latches(r)
    finally:
        r.close()


def _estop_latches(rig: Rig) -> None:
    pressed: list[int] = []

    def press(_block: Any) -> None:  # after the first second of the trial, device time
        if not pressed:
            pressed.append(1)
            rig.firmware.press_estop()

    result = rig.driver.run_trial(command(5.0), press)
    _, fault = rig.first_fault()
    assert not result.completed and fault.kind == FaultKind.emergency_stop
    assert fault.source == "device"
    with pytest.raises(DeviceFault, match="emergency-stop button"):
        rig.driver.arm()  # the button is still pressed
    assert rig.driver.faulted
    rig.firmware.release_estop()
    rig.driver.arm()
    assert rig.driver.run_trial(command(0.5)).completed


@pytest.mark.parametrize("realtime", [False, True], ids=["lockstep", "realtime"])
def test_the_device_times_out_when_commands_stop(realtime: bool,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    rig = Rig(realtime=realtime)
    try:
        _device_times_out(rig, monkeypatch)
    finally:
        rig.close()


def _device_times_out(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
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


@pytest.mark.parametrize("patient", [
    True, pytest.param(False, marks=[pytest.mark.slow, pytest.mark.alone])],
    ids=["patient", "in_time"])
def test_a_device_that_does_not_enable_is_a_fault(patient: bool) -> None:
    rig = Rig(realtime=True, patient=patient)  # (a real-time device streams disabled)
    try:
        rig.inject(drop_commands=1.0)  # it never hears Control(Enable=1)
        start = time.perf_counter()
        result = rig.driver.run_trial(command(5.0))
        at, fault = rig.first_fault()
        assert not result.completed and fault.kind == FaultKind.device_fault
        assert "did not enable" in fault.message
        if not patient:
            assert at - start < 0.2
    finally:
        rig.close()


@pytest.mark.parametrize("realtime", [False, True], ids=["lockstep", "realtime"])
def test_the_device_times_out_without_a_host_heartbeat(realtime: bool) -> None:
    r = Rig(realtime=realtime, messages={"host_heartbeat": None})
    try:
        result = r.driver.run_trial(command(8.0))
        _, fault = r.first_fault()
        assert not result.completed and "HOST_HEARTBEAT_TIMEOUT" in fault.message
        assert np.all(r.firmware.command == 0)
        if not realtime:  # in device periods: just past the device's heartbeat timeout
            assert len(result.samples) == r.firmware.heartbeat_timeout_ticks + 1
    finally:
        r.close()


# -- lock-step: simulated time is not wall time --------------------------------------------
def test_in_lockstep_a_device_starved_for_a_while_is_not_taken_for_a_silent_one(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The device gets no CPU for 0.8 s mid-trial, with the dropped-frames test's 2-ms
    waits: asked again with doubling waits, it is asked 8 times meanwhile, not the 11
    periods that make the 0.1-s state timeout. With waits growing by 2 ms, 0.11 s of
    starvation made the fault (CI, saturated)."""
    original_tick = SimulatedFirmware._tick
    stalled: list[bool] = []

    def tick(self: SimulatedFirmware) -> None:
        if self.enabled and self.legs is not None and self.tick_count == 40 and not stalled:
            stalled.append(True)
            time.sleep(0.8)
        original_tick(self)

    monkeypatch.setattr(SimulatedFirmware, "_tick", tick)
    rig = Rig(realtime=False, lockstep_wait_s=0.002)
    try:
        result = rig.driver.run_trial(command(1.0))
        assert stalled and result.completed and not rig.faults, rig.faults
        assert result.diagnostics["resyncs"] >= 1
    finally:
        rig.close()


def stalls(monkeypatch: pytest.MonkeyPatch, stall_s: float) -> list[str]:
    """Stall the host loop and the simulated device, each for ``stall_s`` of wall time,
    several times a trial (longer than every timeout); returns what stalled, in order."""
    original_process, original_tick = HostLoop.process, SimulatedFirmware._tick
    happened: list[str] = []

    def process(self: HostLoop, run: Any, tick: Any) -> None:
        if tick.index in (20, 60):
            happened.append("host")
            time.sleep(stall_s)
        original_process(self, run, tick)

    def tick(self: SimulatedFirmware) -> None:
        if self.enabled and self.legs is not None and self.tick_count % 100 == 40:
            happened.append("device")
            time.sleep(stall_s)
        original_tick(self)

    monkeypatch.setattr(HostLoop, "process", process)
    monkeypatch.setattr(SimulatedFirmware, "_tick", tick)
    return happened


def test_in_lockstep_stalls_longer_than_every_timeout_are_no_fault(
        monkeypatch: pytest.MonkeyPatch) -> None:
    reference = Rig(realtime=False)
    try:
        expected = reference.driver.run_trial(command(1.5))
    finally:
        reference.close()
    rig = Rig(realtime=False)
    try:
        limits, o = rig.ctx.limits, rig.driver.options
        stall_s = 1.5 * max(limits.loop_timeout_s, limits.state_timeout_s,
                            o.simulated_firmware.command_timeout_s)
        happened = stalls(monkeypatch, stall_s)
        result = rig.driver.run_trial(command(1.5))
        assert happened.count("host") == 2 and happened.count("device") >= 1
        assert result.completed and not rig.faults, rig.faults
        assert rig.driver.watchdog is not None and rig.driver.watchdog.tripped is None
        # and the samples are those of the run that never stalled, to the bit
        assert np.array_equal(result.samples.angle, expected.samples.angle)
        assert np.array_equal(result.samples.torque, expected.samples.torque)
        assert result.diagnostics["incomplete_ticks"] == 0
    finally:
        rig.close()
