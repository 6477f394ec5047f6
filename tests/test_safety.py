"""The safety envelope of the driver base class: limits, latch, re-arm, ramp, watchdogs.

Property tests feed arbitrary stiffness, torque and joint states — NaN, ±inf, huge — to
the envelope alone and through the CAN driver over the virtual bus, and check that every
torque command on the bus is finite and within the limits.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hilo_protocol.config.schema import DeviceLimitsConfig
from hilo_protocol.core_types import BlockCallback, SampleBlock, TrialCommand, TrialResult
from hilo_protocol.device_context import DeviceLimits
from hilo_protocol.drivers.can import driver as can_driver
from hilo_protocol.drivers.can.driver import CanExoskeleton
from hilo_protocol.drivers.can.firmware import SimulatedFirmware
from hilo_protocol.drivers.safety import (
    Fault,
    FaultKind,
    SafetyEnvelope,
    SafetyState,
    Watchdog,
    WatchdogSettings,
)
from hilo_protocol.errors import TrialRejected, UserError
from tests.can_helpers import can_context, command, fake_context, limits
from tests.fakes import FakeExoskeleton

#: The generic layout with IEEE-754 float joint states, so NaN and infinity can be sent.
FLOAT_DBC = Path(__file__).parent / "fixtures" / "exo_float.dbc"
ANY_FLOAT = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                      st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 1e-310]))
PLAUSIBLE_ANGLE = st.floats(-0.6, 1.9)
GRID = st.lists(ANY_FLOAT, min_size=4, max_size=4).map(lambda v: np.array(v).reshape(2, 2))


def envelope(**overrides: Any) -> tuple[SafetyEnvelope, list[Fault]]:
    faults: list[Fault] = []
    return SafetyEnvelope(limits(**overrides), faults.append), faults


# -- the envelope alone -------------------------------------------------------------------
@given(torque=GRID)
def test_any_torque_leaves_the_envelope_finite_and_within_limits(torque: np.ndarray) -> None:
    env, faults = envelope(ramp_s=0.0)
    out = env.limit_torque(torque, 0.01)
    assert np.all(np.isfinite(out)) and np.all(np.abs(out) <= env.limits.max_torque)
    if not np.all(np.isfinite(torque)):
        assert np.all(out == 0) and faults[0].kind == FaultKind.non_finite
        assert env.state == SafetyState.faulted
    else:
        assert np.array_equal(out, np.clip(torque, -40.0, 40.0)) and not faults


@given(stiffness=GRID)
def test_any_stiffness_is_clamped_or_refused(stiffness: np.ndarray) -> None:
    env, faults = envelope()
    out = env.limit_stiffness(stiffness)
    if np.all(np.isfinite(stiffness)):
        assert out is not None and np.all((out >= 0) & (out <= env.limits.max_stiffness))
    else:
        assert out is None and faults[0].kind == FaultKind.non_finite


@given(angle=st.one_of(GRID, st.lists(PLAUSIBLE_ANGLE, min_size=4, max_size=4).map(
    lambda v: np.array(v).reshape(2, 2))), velocity=GRID)
def test_any_joint_state_out_of_limits_trips(angle: np.ndarray, velocity: np.ndarray) -> None:
    env, faults = envelope()
    lim = env.limits
    lo = np.array([lim.hip_angle[0], lim.knee_angle[0]])
    hi = np.array([lim.hip_angle[1], lim.knee_angle[1]])
    inside = bool(np.all((angle >= lo) & (angle <= hi)) and np.all(np.abs(velocity) <=
                                                                   lim.max_velocity))
    fault = env.check_joint_state(angle, velocity)
    assert (fault is None) == inside
    if fault is not None:
        assert env.state == SafetyState.faulted and faults == [fault]
        assert np.all(env.limit_torque(np.ones((2, 2)), 0.01) == 0)  # nothing passes now


def test_the_latch_holds_until_armed_and_torque_ramps_back() -> None:
    env, faults = envelope(ramp_s=1.0)
    env.arm()
    assert env.limit_torque(np.full((2, 2), 10.0), 0.5)[0, 0] == 0.0  # ramp starts at 0
    assert env.limit_torque(np.full((2, 2), 10.0), 0.5)[0, 0] == pytest.approx(5.0)
    assert env.limit_torque(np.full((2, 2), 100.0), 0.5)[0, 0] == pytest.approx(40.0)
    assert env.trip(Fault(FaultKind.device_fault, "first"))
    assert not env.trip(Fault(FaultKind.bus_error, "second"))  # the first fault wins
    assert [f.message for f in faults] == ["first"] and env.fault.message == "first"
    assert np.all(env.limit_torque(np.full((2, 2), 10.0), 0.01) == 0)
    env.arm()
    assert env.state == SafetyState.armed and env.ramp == 0.0
    assert [f.message for f in env.history] == ["first"]


def test_every_clamp_and_fault_is_logged(caplog: pytest.LogCaptureFixture) -> None:
    env, _ = envelope(ramp_s=0.0)
    env.limit_torque(np.array([[100.0, 0.0], [0.0, -100.0]]), 0.01)
    env.limit_stiffness(np.array([[900.0, 0.0], [0.0, 0.0]]))
    env.limit_torque(np.array([[math.nan, 0.0], [0.0, 0.0]]), 0.01)
    text = caplog.text
    assert "clamped to ±40 Nm" in text and "Nm/rad" in text and "not finite" in text
    assert env.counters.torque_clamps == 1 and env.counters.stiffness_clamps == 1


def test_limits_from_the_profile_name_the_bad_key() -> None:
    with pytest.raises(UserError, match=r"device\.limits\.knee_angle_deg"):
        DeviceLimits.from_config(DeviceLimitsConfig(knee_angle_deg=[90.0, 10.0]))
    with pytest.raises(UserError, match=r"device\.limits\.state_timeout_s"):
        DeviceLimits.from_config(DeviceLimitsConfig(state_timeout_s=0.0))
    with pytest.raises(UserError, match=r"device\.limits\.max_torque_nm"):
        DeviceLimits.from_config(DeviceLimitsConfig(max_torque_nm=math.inf))


# -- the watchdog --------------------------------------------------------------------------
class ManualClock:
    """A clock the test moves by hand (the watchdog's time: wall, or a device's)."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += seconds


def test_the_watchdog_catches_a_stalled_and_an_ended_loop() -> None:
    faults: list[Fault] = []
    clock = ManualClock()
    dog = Watchdog(WatchdogSettings(state_timeout_s=0.05, loop_timeout_s=0.05), faults.append,
                   clock=clock)
    release = threading.Event()
    stuck = threading.Thread(target=release.wait, daemon=True)
    stuck.start()
    try:
        dog.supervise(stuck)
        clock.advance(0.05)
        assert dog.check() is None  # silent for exactly the timeout: not yet
        clock.advance(0.001)
        assert dog.check() is not None and faults[0].kind == FaultKind.loop_stalled
        release.set()
        stuck.join()
        dog.supervise(stuck)  # a thread that has ended: whatever the time
        assert dog.check() is not None and faults[1].kind == FaultKind.loop_crashed
    finally:
        release.set()


def test_the_watchdog_thread_trips_by_itself() -> None:
    faults: list[Fault] = []
    dog = Watchdog(WatchdogSettings(state_timeout_s=0.05, loop_timeout_s=0.05,
                                    period_s=0.005), faults.append)
    release = threading.Event()
    stuck = threading.Thread(target=release.wait, daemon=True)
    stuck.start()
    dog.start()
    try:
        dog.supervise(stuck)
        end = time.monotonic() + 10.0  # a hang guard; the timing is bench_can_loop's
        while not faults and time.monotonic() < end:
            time.sleep(0.005)
        assert faults and faults[0].kind == FaultKind.loop_stalled
        assert len(faults) == 1  # one fault per stall, not one per check
    finally:
        release.set()
        dog.stop()


def test_the_watchdog_times_out_joint_states_only_when_expected() -> None:
    faults: list[Fault] = []
    clock = ManualClock()
    dog = Watchdog(WatchdogSettings(state_timeout_s=0.05, loop_timeout_s=0.05), faults.append,
                   clock=clock)
    dog.supervise(threading.current_thread())

    def alive_for(seconds: float) -> Fault | None:  # the loop iterates, no joint state
        for _ in range(round(seconds / 0.002)):
            clock.advance(0.002)
            dog.loop_alive()
            if (fault := dog.check()) is not None:
                return fault
        return None

    assert alive_for(0.1) is None  # not expecting joint states
    dog.expect_joint_states(True)
    assert alive_for(0.048) is None  # within the state timeout
    fault = alive_for(0.01)
    assert fault is not None and fault.kind == FaultKind.joint_state_timeout
    dog.supervise(threading.current_thread())
    dog.expect_joint_states(True)
    clock.advance(0.06)  # the loop stuck too: the loop is the cause
    fault = dog.check()
    assert fault is not None and fault.kind == FaultKind.loop_stalled


def test_on_device_time_the_watchdog_waits_for_the_device() -> None:
    """Lock-step: the clock is the device's; wall time passing without it is no stall."""
    faults: list[Fault] = []
    device = ManualClock()
    dog = Watchdog(WatchdogSettings(state_timeout_s=0.05, loop_timeout_s=0.05), faults.append)
    dog.use_clock(device)
    dog.supervise(threading.current_thread())
    dog.expect_joint_states(True)
    time.sleep(0.06)  # longer than every timeout, in wall time
    assert dog.now() == device() and dog.check() is None and not faults
    device.advance(0.06)  # sixty milliseconds of device time without a sign of life
    fault = dog.check()
    assert fault is not None and fault.kind == FaultKind.loop_stalled


def test_every_re_arm_restores_the_watchdog() -> None:
    """Stall → re-arm → stall, in the watchdog's own (simulated) time: each stall trips
    once the loop has been silent for more than ``loop_timeout_s``, not before, and after
    every re-arm again — also when another fault had latched first."""
    env, faults = envelope()
    clock = ManualClock()
    dog = Watchdog(WatchdogSettings(state_timeout_s=0.05, loop_timeout_s=0.05), env.trip,
                   clock=clock)
    env.add_arm_listener(dog.rearm)
    dog.supervise(threading.current_thread())
    for cycle in range(4):
        clock.advance(1.0)
        before = dog.now()
        dog.loop_alive()  # the loop's last sign of life; it stalls from here
        after = dog.now()
        if cycle == 3:  # an operator's stop latched first: the watchdog's trip is not heard
            env.trip(Fault(FaultKind.emergency_stop, "stop", "operator"))
        assert dog.check(now=before + 0.049) is None  # within the watchdog time: quiet
        fault = dog.check(now=after + 0.051)  # beyond it: caught
        assert fault is not None and fault.kind == FaultKind.loop_stalled
        assert dog.check(now=after + 10.0) is None  # one fault per stall, not one per check
        env.arm()  # the operator's re-arm
        assert dog.tripped is None
    assert dog.check(now=dog.now() + 10.0) is not None  # still stalled: caught again
    assert [f.kind for f in faults] == [FaultKind.loop_stalled] * 3 + [
        FaultKind.emergency_stop, FaultKind.loop_stalled]


# -- the base class on every driver -------------------------------------------------------
class OddFake(FakeExoskeleton):
    """A fake whose trial goes wrong as told."""

    failure = "none"

    def _run_trial(self, command: TrialCommand, on_block: BlockCallback | None) -> TrialResult:
        if self.failure == "raise":
            raise RuntimeError("transport broke")
        if self.failure == "interrupt":
            raise KeyboardInterrupt
        result = super()._run_trial(command, None)
        block = result.samples
        if self.failure == "nan_angle":
            block.angle[5, 0, 1] = math.nan
        if self.failure == "wild_torque":
            block.torque[5, 1, 0] = 1e9
        if on_block is not None:
            on_block(block)
        return result


@pytest.mark.parametrize(("failure", "kind"), [("nan_angle", "non_finite"),
                                               ("wild_torque", "driver_error"),
                                               ("raise", "driver_error")])
def test_a_bad_trial_is_a_fault_and_the_device_safe(failure: str, kind: str) -> None:
    driver = OddFake(fake_context())
    driver.failure = failure
    result = driver.run_trial(command())
    assert not result.completed and result.diagnostics["fault"]["kind"] == kind
    assert driver.faulted and driver.safe_calls >= 1


def test_interrupts_and_rejections_pass_through_after_the_safe_state() -> None:
    driver = OddFake(fake_context())
    driver.failure = "interrupt"
    with pytest.raises(KeyboardInterrupt):
        driver.run_trial(command())
    assert driver.safe_calls == 1 and not driver.faulted

    def reject(_block: SampleBlock) -> None:
        raise TrialRejected("d1/test")

    driver.failure = "none"
    with pytest.raises(TrialRejected):
        driver.run_trial(command(), reject)
    assert driver.safe_calls == 2 and not driver.faulted


# -- every frame on the bus, for arbitrary inputs ------------------------------------------
class ScriptedFirmware(SimulatedFirmware):
    """The simulated firmware, reporting whatever joint state the test scripts."""

    script: tuple[np.ndarray, np.ndarray] | None = None

    def _tick(self) -> None:
        # the velocity is the change from the scripted angle, which may be ±1e308: an
        # overflow there (an error under the suite's warning filter) would crash the
        # firmware's thread — and the next re-arm, unanswered, fails (a CI run)
        with np.errstate(over="ignore", invalid="ignore"):
            super()._tick()

    def _send_states(self) -> None:
        if self.script is not None:
            self.angle, self.velocity = self.script
        super()._send_states()


def torque_frames_on(bus: can.BusABC, ids: set[int]) -> list[float]:
    """Every torque command that passed on ``bus`` since the last call."""
    driver_layout = torque_frames_on.layout  # type: ignore[attr-defined]
    out = []
    while (msg := bus.recv(0.0)) is not None:
        if msg.arbitration_id in ids:
            out.append(driver_layout.torque_command.decode(msg.data)["torque"])
    return out


def test_every_torque_command_on_the_bus_is_within_limits(monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    monkeypatch.setattr(can_driver, "SimulatedFirmware", ScriptedFirmware)
    ctx = can_context(limit_overrides={"ramp_s": 0.0}, database=str(FLOAT_DBC),
                      heartbeat_period_s=0.01,
                      heartbeat_timeout_s=0.5, lockstep_wait_s=0.002,
                      signals={"joint_state": {"torque": None, "counter": None,
                                               "enabled": None, "faulted": None,
                                               "estopped": None}})
    driver = CanExoskeleton(ctx)
    monitor = can.Bus(interface="virtual", channel=ctx.options["channel"])
    firmware = driver.firmware
    assert isinstance(firmware, ScriptedFirmware)
    ids = set(driver.layout.torque_command.frame_ids)
    torque_frames_on.layout = driver.layout  # type: ignore[attr-defined]
    seen = {"frames": 0, "faults": 0, "clamped": 0, "max": 0.0}

    @settings(max_examples=150, deadline=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(stiffness=st.one_of(GRID, st.just(np.full((2, 2), 400.0))),
           angle=st.one_of(GRID, st.lists(PLAUSIBLE_ANGLE, min_size=4, max_size=4).map(
               lambda v: np.array(v).reshape(2, 2))),
           velocity=st.one_of(GRID, st.just(np.zeros((2, 2)))))
    def check(stiffness: np.ndarray, angle: np.ndarray, velocity: np.ndarray) -> None:
        if driver.faulted:
            driver.arm()
        firmware.script = (angle, velocity)
        result = driver.run_trial(TrialCommand("d1/p", 0.03, stiffness, True, 1))
        torques = torque_frames_on(monitor, ids)
        seen["frames"] += len(torques)
        seen["max"] = max([seen["max"], *map(abs, torques)])
        seen["faults"] += int(not result.completed)
        seen["clamped"] += result.diagnostics.get("stiffness_clamps", 0)
        assert all(math.isfinite(t) and abs(t) <= ctx.limits.max_torque for t in torques)
        assert firmware.stats["over_limit"] == 0

    try:
        check()
    finally:
        monitor.shutdown()
        driver.close()
    assert seen["frames"] > 100 and seen["faults"] > 10  # both paths were exercised
    assert seen["max"] == pytest.approx(ctx.limits.max_torque)  # saturated commands too
