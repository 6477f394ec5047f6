"""The safe-state contract over the virtual bus (docs/can.md §4), frames decoded with cantools.

* The device applies a safe-state command — a torque command with ``Enable`` = 0 or
  ``Torque`` = 0 — at its next period whatever its ``Counter``, on every profile, so the
  safe state needs neither the ``Control`` frame nor a fresh counter.
* The host's safe-state commands carry the live counter anyway.
* Once the safe state has begun nothing but safe-state commands reach the bus until the
  next trial after a re-arm — not even the rest of a tick from a sender that stalled.
* Every re-arm restores the watchdog: stall → re-arm → stall is caught every time.

Nothing is mocked: the CAN driver and its simulated firmware run on a virtual channel; a
second node on the channel (:class:`~tests.can_helpers.BusMonitor`) logs and decodes
every frame from the shipped DBC. Faults are injected — a frame lost on the wire, a
sensor out of range, a thread blocked on an event — and assertions are about the order
and content of frames and about device periods, never wall-clock deadlines.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hilo_protocol.drivers.can import driver as can_driver
from hilo_protocol.drivers.can import firmware as can_firmware
from hilo_protocol.drivers.can.driver import CanExoskeleton
from hilo_protocol.drivers.can.firmware import SimulatedFirmware
from hilo_protocol.drivers.can.loop import HostLoop, TrialRun
from hilo_protocol.drivers.safety import Fault, FaultKind
from tests.can_helpers import DBC, BusMonitor, Seen, can_context, command

#: Generous bounds on waiting for an event, so a hung test fails instead of hanging.
HANG_S = 10.0
#: Profiles that differ in what a torque command carries (the guarantee holds on each).
PROFILES = {
    "generic": {},
    "no_enable_bit": {"signals": {"torque_command": {"enable": None}}},
    "no_command_counter": {"signals": {"torque_command": {"counter": None}}},
}


def encode(name: str, joint: int | None = None, **signals: float) -> can.Message:
    """A frame of the shipped DBC, encoded with cantools (joint: 0..3 for per-joint ones)."""
    message = DBC.get_message_by_name(name)
    data = {s.name: 0 for s in message.signals} | signals
    frame_id = message.frame_id + (0 if joint is None else joint + 1)
    return can.Message(arbitration_id=frame_id, data=message.encode(data),
                       is_extended_id=False)


def states_after(seen: list[Seen], index: int) -> list[Seen]:
    """The joint-state frames after position ``index``."""
    return [s for s in seen if s.index > index and s.message == "JointState"]


# -- the device's side: a safe-state command is applied whatever its counter ---------------
class Device:
    """The simulated firmware (as the driver starts it, lock-step) stepped by this test."""

    def __init__(self, **options: Any) -> None:
        self.driver = CanExoskeleton(can_context(**options))
        self.driver.start_day(1, None)
        assert self.driver.firmware is not None
        self.firmware = self.driver.firmware
        self.host = BusMonitor(self.driver.options.channel)

    def wait_states(self, counter: int) -> dict[int, Seen]:
        """The four joint states with ``counter`` (the device's answer to a step)."""
        got: dict[int, Seen] = {}
        while len(got) < 4:
            s = self.host.wait_for(lambda s: s.message == "JointState"
                                   and s.signals["Counter"] == counter)
            assert s.joint is not None
            got[s.joint] = s
        return got

    def enable(self) -> int:
        """Control(Enable=1); the counter of the states the device answers with."""
        counter = self.firmware.counter
        self.host.bus.send(encode("Control", Enable=1))
        self.wait_states(counter)
        return counter

    def step(self, counter: int, torque: float, enable: int = 1,
             command_counter: int | None = None) -> dict[int, Seen]:
        """One period: a command per joint answering ``counter``, the host's heartbeat (in
        lock-step the device counts its timeout in periods), then Sync(counter)."""
        self.host.bus.send(encode("HostHeartbeat", State=1))
        for joint in range(4):
            self.host.bus.send(encode("TorqueCommand", joint, Torque=torque, Enable=enable,
                                      Counter=counter if command_counter is None
                                      else command_counter))
        self.host.bus.send(encode("Sync", Counter=counter))
        return self.wait_states((counter + 1) % 256)

    def close(self) -> None:
        self.host.bus.send(encode("Control", Enable=0))
        self.host.close()
        self.driver.close()


@pytest.fixture
def device() -> Iterator[Device]:
    d = Device()
    yield d
    d.close()


def applied(states: dict[int, Seen]) -> list[float]:
    """The torque each joint reports applying, left hip to right knee."""
    return [states[j].signals["Torque"] for j in range(4)]


def test_a_safe_state_command_is_applied_whatever_its_counter(device: Device) -> None:
    counter = device.enable()
    for _ in range(30):  # the counter moves well past any "recent" window
        device.step(counter, 12.5)
        counter = (counter + 1) % 256
    assert applied(device.step(counter, 12.5)) == [12.5] * 4
    counter = (counter + 1) % 256
    seen = {"examples": 0}

    @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(stale=st.integers(0, 255), torque=st.floats(-40.0, 40.0),
           zero_torque=st.booleans())
    def check(stale: int, torque: float, zero_torque: bool) -> None:
        nonlocal counter
        assert applied(device.step(counter, 20.0)) == [20.0] * 4  # torque is applied ...
        counter = (counter + 1) % 256
        # ... then one safe-state command per joint with any counter, current or not:
        # Torque=0 (Enable either way), or Enable=0 with any torque value in it
        enable = int(zero_torque and stale % 2 == 1)
        states = device.step(counter, 0.0 if zero_torque else round(torque, 2),
                             enable=enable, command_counter=stale)
        counter = (counter + 1) % 256
        assert applied(states) == [0.0] * 4  # zero torque from the very next period
        seen["examples"] += 1

    check()
    assert seen["examples"] > 10
    assert device.firmware.fault_code is None  # never refused, never a fault


def test_a_stale_command_asking_for_torque_is_still_refused(device: Device) -> None:
    counter = device.enable()
    for _ in range(30):
        device.step(counter, 10.0)
        counter = (counter + 1) % 256
    stale_before = device.firmware.stats["stale_commands"]
    states = device.step(counter, 30.0, command_counter=(counter - 20) % 256)
    assert applied(states) == [10.0] * 4  # the stale 30 Nm is as if missing
    assert device.firmware.stats["stale_commands"] == stale_before + 4


# -- the host's side: the safe state reaches the device with the Control frame lost -------
class OutOfRangeFirmware(SimulatedFirmware):
    """Reports the left knee at 130° (beyond the 120° limit) from its 50th enabled period."""

    enabled_since: int | None = None

    def _send_states(self) -> None:
        if not self.enabled:
            self.enabled_since = None
        elif self.enabled_since is None:
            self.enabled_since = self.tick_count
        if self.enabled_since is None or self.tick_count - self.enabled_since < 50:
            super()._send_states()
            return
        real = self.angle
        self.angle = np.array(real)
        self.angle[0, 1] = math.radians(130.0)
        try:
            super()._send_states()
        finally:
            self.angle = real


def lose_disable_frames(driver: CanExoskeleton, monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Every Control(Enable=0) the host sends is lost on the wire; returns their count.

    The driver's wait for the simulated device to process the disable after the trial
    (:func:`~hilo_protocol.drivers.can.firmware.settle`) then cannot end but by its hang
    guard: 1 s here, not 30 s — these tests look at the bus, not at that wait.
    """
    monkeypatch.setattr(can_firmware, "SETTLE_GUARD_S", 1.0)
    control = DBC.get_message_by_name("Control")
    real_send = driver.bus.send
    lost: list[int] = []

    def send(msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == control.frame_id and not control.decode(msg.data)["Enable"]:
            lost.append(1)
            return
        real_send(msg, timeout)

    monkeypatch.setattr(driver.bus, "send", send)
    return lost


@pytest.mark.parametrize("profile", PROFILES)
def test_zero_torque_within_one_period_after_an_angle_fault_without_the_control_frame(
        profile: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(can_driver, "SimulatedFirmware", OutOfRangeFirmware)
    driver = CanExoskeleton(can_context(limit_overrides={"ramp_s": 0.0},
                                        **PROFILES[profile]))  # (lock-step: no timing)
    monitor = BusMonitor(driver.options.channel)
    try:
        driver.start_day(1, None)
        firmware = driver.firmware
        assert isinstance(firmware, OutOfRangeFirmware)
        lost = lose_disable_frames(driver, monkeypatch)
        result = driver.run_trial(command(3.0, k=400.0))
        fault = driver.safety.fault
        assert not result.completed and fault is not None
        assert fault.kind == FaultKind.angle_limit and lost  # the disable never arrived
        assert firmware.enabled  # so the device is still enabled ...
        assert np.all(firmware.command == 0)  # ... but will apply zero torque next period
        seen = monitor.poll()
        out = next(s.index for s in seen if s.message == "JointState"
                   and s.signals["Angle"] > math.radians(125.0))
        before = [s for s in states_after(seen, out - 8) if s.index < out]
        assert max(abs(s.signals["Torque"]) for s in before) > 1.0  # torque was applied
        commands = [s for s in seen if s.index > out and s.message == "TorqueCommand"]
        assert {s.joint for s in commands[:4]} == {0, 1, 2, 3}  # the safe state, every joint
        assert all(s.signals["Torque"] == 0 for s in commands)
        # one more device period (lock-step: the host steps it), as the device sees it
        stepped = (firmware.counter + 1) % 256
        monitor.bus.send(encode("Sync", Counter=firmware.counter))
        monitor.wait_for(lambda s: s.message == "JointState" and s.joint == 3
                         and s.signals["Counter"] == stepped)
        after = [s for s in monitor.seen if s.message == "JointState"
                 and s.signals["Counter"] == stepped]
        assert sorted((s.joint, s.signals["Torque"]) for s in after) == [
            (j, 0.0) for j in range(4)]
        assert firmware.stats["safe_state_commands"] >= 4
    finally:
        monitor.close()
        driver.close()


def test_in_real_time_the_next_period_applies_zero_torque(monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    monkeypatch.setattr(can_driver, "SimulatedFirmware", OutOfRangeFirmware)
    driver = CanExoskeleton(can_context(realtime=True, patient=True,
                                        limit_overrides={"ramp_s": 0.0}))
    monitor = BusMonitor(driver.options.channel)
    try:
        driver.start_day(1, None)
        lose_disable_frames(driver, monkeypatch)
        result = driver.run_trial(command(3.0, k=400.0))
        fault = driver.safety.fault
        assert not result.completed and fault is not None
        assert fault.kind == FaultKind.angle_limit, fault
        seen = monitor.poll()
        first_safe = next(s.index for s in seen if s.message == "TorqueCommand"
                          and s.is_safe_state)
        before = [s for s in states_after(seen, first_safe - 12) if s.index < first_safe]
        assert max(abs(s.signals["Torque"]) for s in before) > 1.0  # torque was applied
        later = states_after(seen, first_safe)
        # the period the device was already in may end with the old torque; every one after
        # it is at zero (in device periods, whatever the host's load)
        current = later[0].signals["Counter"]
        following = [s for s in later if s.signals["Counter"] != current]
        assert len({s.signals["Counter"] for s in following}) >= 5
        assert all(s.signals["Torque"] == 0 for s in following)
    finally:
        monitor.close()
        driver.close()


def test_the_safe_state_commands_carry_the_live_counter() -> None:
    driver = CanExoskeleton(can_context())
    monitor = BusMonitor(driver.options.channel)
    try:
        driver.start_day(1, None)
        assert driver.run_trial(command(0.5)).completed
        seen = monitor.poll()
        first_safe = next(s.index for s in seen if s.message == "TorqueCommand"
                          and s.is_safe_state)
        last_state = [s for s in seen if s.message == "JointState" and s.index < first_safe][-1]
        safe = [s for s in seen if s.index >= first_safe and s.message == "TorqueCommand"][:4]
        assert [s.joint for s in safe] == [0, 1, 2, 3]
        assert all(s.is_safe_state for s in safe)
        counters = {s.signals["Counter"] for s in safe}
        assert len(counters) == 1  # the last counter the host heard: the latest on the bus
        behind = (last_state.signals["Counter"] - counters.pop()) % 256  # or, if the host had
        assert behind in (0, 1)  # not yet read that one when the trial ended, the one before
    finally:
        monitor.close()
        driver.close()


# -- nothing but the safe state after it, even from a stalled sender ------------------------
def test_a_stalled_sender_sends_nothing_after_the_safe_state(monkeypatch: pytest.MonkeyPatch
                                                             ) -> None:
    # real time: a stall is a fault there (in lock-step a stalled host stops the device too)
    driver = CanExoskeleton(can_context(realtime=True, patient=True))
    monitor = BusMonitor(driver.options.channel)
    faults: list[tuple[bool, Fault]] = []
    stalled, release, resumed = threading.Event(), threading.Event(), threading.Event()
    outcome: list[bool] = []
    second_joint = driver.layout.torque_command.frame_ids[1]
    original = CanExoskeleton._send

    def _send(self: CanExoskeleton, msg: can.Message, *args: Any, **kwargs: Any) -> bool:
        run = self.loop.run
        if (msg.arbitration_id == second_joint and run is not None
                and run.counts["ticks"] >= 50 and not stalled.is_set()):
            stalled.set()  # the host loop stops between the 1st and 2nd command of a tick
            release.wait(HANG_S)
            outcome.append(original(self, msg, *args, **kwargs))
            resumed.set()
            return outcome[-1]
        return original(self, msg, *args, **kwargs)

    monkeypatch.setattr(CanExoskeleton, "_send", _send)
    try:
        driver.start_day(1, None)
        driver.add_fault_listener(lambda f: faults.append((release.is_set(), f)))
        result = driver.run_trial(command(5.0))  # returns at the watchdog's fault
        assert stalled.is_set() and not result.completed
        released_first, fault = faults[0]
        assert fault.kind == FaultKind.loop_stalled and not released_first
        driver.safe_state()  # the engine's own safe state, too
        release.set()
        assert resumed.wait(HANG_S)
        assert outcome == [False]  # the stalled command was held back
        driver.loop.thread.join(0.2)  # (the loop goes on; give it time to try more)
        seen = monitor.poll()
        first_safe = next(s.index for s in seen if s.message == "TorqueCommand"
                          and s.is_safe_state)
        after = [s for s in seen if s.index > first_safe and s.is_command]
        assert after and all(s.is_safe_state for s in after), [
            (s.message, s.signals) for s in after if not s.is_safe_state]
        driver.arm()
        assert driver.run_trial(command(1.0)).completed  # live commands again after arm
        live = [s for s in monitor.poll() if s.message == "TorqueCommand"
                and s.index > seen[-1].index and s.signals["Enable"] == 1]
        assert len(live) >= 4 * 50  # (real time on a busy machine: ticks may be lost)
    finally:
        release.set()
        monitor.close()
        driver.close()


# -- every re-arm restores the watchdog ---------------------------------------------------
def test_stall_re_arm_stall_is_caught_every_time(monkeypatch: pytest.MonkeyPatch) -> None:
    driver = CanExoskeleton(can_context(realtime=True, patient=True))  # (as above)
    faults: list[tuple[int, bool, Fault]] = []
    cycle = {"n": 0}
    stalled: list[threading.Event] = []
    releases: list[threading.Event] = []
    original = HostLoop.process

    def process(self: HostLoop, run: TrialRun, tick: Any) -> None:
        if tick.index == 30 and len(stalled) == cycle["n"] + 1 and not stalled[-1].is_set():
            stalled[-1].set()
            releases[-1].wait(HANG_S)  # the loop is stuck until the test lets it go
        original(self, run, tick)

    monkeypatch.setattr(HostLoop, "process", process)
    try:
        driver.start_day(1, None)
        driver.add_fault_listener(
            lambda f: faults.append((cycle["n"], releases[-1].is_set(), f)))
        for n in range(3):
            cycle["n"] = n
            stalled.append(threading.Event())
            releases.append(threading.Event())
            result = driver.run_trial(command(5.0))  # ends at the watchdog's fault
            assert stalled[n].is_set() and not result.completed
            mine = [(released, f) for c, released, f in faults if c == n]
            assert mine, f"stall {n + 1} was not caught"
            released, fault = mine[0]
            assert fault.kind == FaultKind.loop_stalled
            assert not released  # caught while the loop was still stuck, not when it woke
            releases[n].set()
            driver.arm()
            assert driver.watchdog is not None and driver.watchdog.tripped is None
        assert [f.kind for f in driver.safety.history] == [FaultKind.loop_stalled] * 3
    finally:
        for r in releases:
            r.set()
        driver.close()


@pytest.mark.parametrize("isolated", [False, True], ids=["in-process", "isolated"])
def test_a_re_arm_is_not_answered_by_a_heartbeat_from_before_the_stop(isolated: bool) -> None:
    """A slow device: every frame it receives is handled 0.3 s later, while its
    heartbeats (every 0.1 s) go on reporting the state before. An emergency stop then an
    immediate re-arm: the heartbeats heard just after the clear still say ``disabled``
    (from before the stop); the re-arm must wait for the device's own report of the stop
    and then for its clear, so that the next trial runs (a CI run of the conformance
    suite: the stop's fault frame came after the re-arm and stopped the next trial)."""
    from hilo_protocol.drivers.can.isolated import IsolatedCan
    context = can_context(realtime=True, patient=True, simulated_firmware={
        "faults": {"receive_delay_s": 0.3}})
    driver = IsolatedCan(context) if isolated else CanExoskeleton(context)
    try:
        driver.emergency_stop("the operator's button")
        driver.arm()
        assert not driver.faulted
        result = driver.run_trial(command(1.0))
        assert result.completed, (result.fault, driver.safety.history)
        assert not driver.faulted
    finally:
        driver.close()


def test_a_re_arm_the_device_does_not_answer_says_so() -> None:
    """A device fallen silent (its firmware's thread gone, the cable out): the re-arm is
    refused naming the missing heartbeat, not "still reports 'enabled'"."""
    from hilo_protocol.drivers.can.options import FirmwareFaults
    from hilo_protocol.errors import DeviceFault
    driver = CanExoskeleton(can_context(realtime=True, patient=True))
    try:
        assert driver.firmware is not None
        driver.firmware.set_faults(FirmwareFaults(silent_after_s=0.0))
        driver.safety.trip(Fault(FaultKind.driver_error, "a test"))
        with pytest.raises(DeviceFault, match="did not answer the re-arm: no DeviceHeartbeat"):
            driver.arm()
        assert driver.faulted
    finally:
        driver.close()


def test_a_gap_past_the_trials_end_counts_lost_ticks_up_to_its_end() -> None:
    """A device (or host) stalled for 1.2 s of a 1 s trial: the states jump from sample 10
    to 131. The trial ends; its ticks are 11 samples and 89 lost — not 121 (CI, under
    saturation: 11 + 121 ≠ 100)."""
    from hilo_protocol.drivers.can.layout import JointState

    run = TrialRun(100, None, 0, 100.0, 256)  # type: ignore[arg-type]

    def frames(counter: int) -> None:
        for joint in range(4):
            tick = run.accept(JointState(joint, 0.0, 0.0, 0.0, counter, True, False, False), 0.0)
            if tick is not None and tick.index < run.n:  # as HostLoop.process does
                run.record(tick, *(np.zeros((2, 2)),) * 4, 0.0, 0.0)

    for c in range(11):
        frames(c)
    frames(131)
    frames(132)  # closes the tick of 131, past the end: not a sample
    assert run.counts["ticks"] == 11 and run.counts["lost_ticks"] == 89


def test_without_an_emergency_stop_message_a_re_arm_waits_for_no_report(
        caplog: pytest.LogCaptureFixture) -> None:
    """A profile with a device heartbeat but no EmergencyStop message sends the device no
    stop: the re-arm has no report of it to wait for (it would wait its whole timeout,
    then warn)."""
    driver = CanExoskeleton(can_context(realtime=True, patient=True,
                                        messages={"emergency_stop": None}))
    try:
        assert driver.layout.frame("emergency_stop") is None
        driver.emergency_stop("the operator's button")
        with caplog.at_level("WARNING", logger="hilo_protocol.drivers.can.driver"):
            driver.arm()
        assert not [r for r in caplog.records if "did not report" in r.getMessage()]
        assert driver.run_trial(command(0.5)).completed
    finally:
        driver.close()
