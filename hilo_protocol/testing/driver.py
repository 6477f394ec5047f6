"""The driver conformance suite: written once, run against every driver (pytest needed).

After python-can's back-to-back suite: each driver gets a subclass that says how to make
it (:meth:`DriverConformance.make_driver`); the repository's ``tests/test_conformance.py``
runs it for the fake, the simulator and the CAN driver (lock-step and real time on the
virtual bus, and — marked ``hardware`` — on a real bus). A lab checking its own driver or
its own device does the same in a test file of its own, on an installed package::

    # test_our_exo.py — run with: pytest test_our_exo.py
    from hilo_protocol.drivers import create_driver
    from hilo_protocol.drivers.base import DeviceDriver
    from hilo_protocol.testing.can_wire import CanWire
    from hilo_protocol.testing.driver import CommandMonitor, DriverConformance, profile_context

    class TestOurExo(DriverConformance):
        streaming = True  # it commands torque sample by sample through limit_torque

        def make_driver(self) -> DeviceDriver:
            return create_driver("can", profile_context(
                "exo_h3", realtime=True, interface="socketcan", channel="can0",
                simulated_firmware={"enabled": False}))

        def command_monitor(self, driver: DeviceDriver) -> CommandMonitor:
            return CanWire(driver.context.options)  # a second node on can0

What it checks: a trial's samples (count, shapes, time, finite, within the limits),
stiffness clamping, a non-finite stiffness as a fault never sent, the fault latch and the
explicit re-arm, the emergency stop (from the trial's own callback and from another
thread), a rejected trial, an unassisted trial's zero torque, JSON state that restores,
an idempotent close, and for streaming drivers the watchdog and the torque ramp.

And the safe-state contract (docs/can.md §4): ``safe_state()`` is no fault; every re-arm
restores every guard (the latch, and for streaming drivers the watchdog, which catches
the next stall like the first); and — for drivers whose wire the subclass can watch
(:meth:`DriverConformance.command_monitor`, decoded independently of the driver) — after
a fault every joint gets a zero-torque command, nothing but safe-state commands reach the
device until the re-arm, and live commands come back after it.

This module imports pytest (its fixture and skips): install it with
``pip install "hilo-protocol[conformance]"`` (or any pytest ≥ 8).
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pytest

from hilo_protocol.core_types import SampleBlock, TrialCommand
from hilo_protocol.device_context import DeviceContext, DeviceLimits
from hilo_protocol.drivers.base import DeviceDriver
from hilo_protocol.drivers.safety import Fault, FaultKind
from hilo_protocol.errors import TrialRejected

__all__ = ["CommandMonitor", "DriverConformance", "WireCommand", "command", "profile_context"]


def command(duration_s: float = 1.0, k: float = 200.0, assisted: bool = True, seed: int = 7,
            step_id: str = "d1/test") -> TrialCommand:
    """A trial command with stiffness ``k`` on the trained (left) leg, 50 on the other."""
    stiffness = np.array([[k, k], [50.0, 50.0]])
    return TrialCommand(step_id, duration_s, stiffness, assisted, seed)


def profile_context(profile: str | Path = "exo_h3", *, realtime: bool = False,
                    rate_hz: float | None = None, seed: int = 1,
                    limits: dict[str, Any] | None = None, **options: Any) -> DeviceContext:
    """A driver context from a device profile, as the suite's drivers get it.

    ``profile``: a shipped profile's name (``exo_h3``, ``technaid_h3``, ``sim``) or a
    profile file of the lab's own; ``limits``: config keys overriding the profile's
    (``{"max_torque_nm": 5.0}`` for a first run on the device); ``options``: the
    profile's options overridden key by key (nested mappings merged), e.g.
    ``interface="socketcan", channel="can0", simulated_firmware={"enabled": False}``.
    The participant is ``S1`` (seed ``seed``), trained leg left, the normative path and
    the default controller; device time in lock-step, the wall clock if ``realtime``. On
    python-can's virtual bus (the shipped CAN profiles' default, with their simulated
    firmware) every context gets a channel of its own unless ``channel`` is given, so the
    two drivers one check opens at once do not hear each other.
    """
    from omegaconf import OmegaConf

    from hilo_protocol.clock import SimulatedClock, WallClock
    from hilo_protocol.config.schema import DeviceLimitsConfig
    from hilo_protocol.controller import ControllerSettings
    from hilo_protocol.reference_path import NORMATIVE_FOURIER, path_from_fourier
    from hilo_protocol.resources import devices_dir

    path = Path(profile)
    if path.suffix not in (".yaml", ".yml"):
        path = devices_dir() / f"{profile}.yaml"
    cfg: dict[str, Any] = OmegaConf.to_container(OmegaConf.load(path),  # type: ignore[assignment]
                                                 resolve=True)
    device_limits = DeviceLimits.from_config(DeviceLimitsConfig(**{**cfg.get("limits", {}),
                                                                   **(limits or {})}))
    return DeviceContext(
        participant_id="S1", participant_seed=seed, trained_leg="left",
        reference_path=path_from_fourier(NORMATIVE_FOURIER, 1000),
        controller=ControllerSettings(math.radians(1.0), 10.0, 40.0), limits=device_limits,
        rate_hz=float(rate_hz if rate_hz is not None else cfg.get("rate_hz", 100.0)),
        clock=WallClock() if realtime else SimulatedClock(), realtime=realtime,
        options=_with_own_virtual_channel(_merge(cfg.get("options") or {}, options),
                                          "channel" in options))


_virtual_channels = itertools.count()


def _with_own_virtual_channel(options: dict[str, Any], given: bool) -> dict[str, Any]:
    if options.get("interface") == "virtual" and not given:
        channel = options.get("channel", "hilo")
        options["channel"] = f"{channel}-{os.getpid()}-{next(_virtual_channels)}"
    return options


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


@dataclass(frozen=True)
class WireCommand:
    """One command as the device received it, decoded independently of the driver."""

    kind: str  # "torque" (one joint), "enable" (the whole device) or "step" (lock-step)
    joint: int | None = None  # 0..3, left hip to right knee, for "torque"
    torque: float = 0.0  # Nm
    enable: bool = False

    @property
    def safe(self) -> bool:
        """A safe-state command: zero torque with the enable off, or a disable."""
        if self.kind == "torque":
            return self.torque == 0 and not self.enable
        return self.kind == "enable" and not self.enable


class CommandMonitor(Protocol):
    """Watches what reaches the device (a bus logger, a second socket, ...)."""

    def commands(self) -> list[WireCommand]:
        """Every command seen since the monitor opened, in order."""
        ...

    def close(self) -> None:
        """Stop watching."""
        ...


class DriverConformance:
    """Subclass with ``make_driver``; every ``test_*`` here then runs for that driver."""

    #: Length of the trials the suite runs (seconds of device time).
    trial_s: float = 1.0
    #: The driver commands torque sample by sample (watchdog, ramp, threaded stop).
    streaming: bool = False
    #: Longest an emergency stop from another thread may take to end a trial. By default a
    #: hang guard (the 60 s trial ends at the stop, not at its end), so that the suite
    #: passes on a machine saturated by other work; a subclass that checks the timing
    #: (hardware, CI's slow stage) sets it tight.
    stop_within_s: float = 5.0

    def make_driver(self) -> DeviceDriver:
        """A new, open driver."""
        raise NotImplementedError

    def command_monitor(self, driver: DeviceDriver) -> CommandMonitor | None:
        """A monitor of what reaches ``driver``'s device (None: the wire is not visible)."""
        return None

    @pytest.fixture
    def driver(self) -> Iterator[DeviceDriver]:
        d = self.make_driver()
        d.start_day(1, None)
        yield d
        d.close()

    # -- trials -------------------------------------------------------------------------
    def test_a_trial_returns_its_samples(self, driver: DeviceDriver) -> None:
        blocks: list[SampleBlock] = []
        result = driver.run_trial(command(self.trial_s), blocks.append)
        n = round(self.trial_s * driver.context.rate_hz)
        assert result.completed and result.fault is None, result.fault
        assert len(result.samples) == n and sum(len(b) for b in blocks) == n
        s = result.samples
        assert s.angle.shape == s.reference.shape == s.torque.shape == (n, 2, 2)
        assert np.all(np.diff(s.time_s) > 0) and s.time_s[0] >= 0
        assert np.all(np.isfinite(s.angle)) and np.all(np.isfinite(s.torque))
        assert np.abs(s.torque).max() <= driver.context.limits.max_torque + 1e-9
        assert np.abs(s.torque).max() > 0  # assisted
        json.dumps(result.diagnostics)

    def test_stiffness_is_clamped_to_the_limits(self, driver: DeviceDriver) -> None:
        limit = driver.context.limits.max_stiffness
        k = np.array([[10 * limit, -5.0], [50.0, 1e300]])
        result = driver.run_trial(TrialCommand("d1/clamp", self.trial_s, k, True, 1))
        assert result.completed
        assert np.all(result.stiffness >= 0) and np.all(result.stiffness <= limit)
        assert result.diagnostics["stiffness_clamps"] == 1

    def test_non_finite_stiffness_is_a_fault_until_re_armed(self, driver: DeviceDriver) -> None:
        faults: list[Fault] = []
        driver.add_fault_listener(faults.append)
        k = np.array([[np.nan, 100.0], [50.0, np.inf]])
        result = driver.run_trial(TrialCommand("d1/nan", self.trial_s, k, True, 1))
        assert not result.completed and len(result.samples) == 0
        assert faults and faults[0].kind == FaultKind.non_finite and driver.faulted
        refused = driver.run_trial(command(self.trial_s))
        assert not refused.completed and "re-arm" in (refused.fault or "")
        driver.arm()
        assert not driver.faulted and driver.run_trial(command(self.trial_s)).completed

    def test_an_unassisted_trial_applies_no_torque(self, driver: DeviceDriver) -> None:
        result = driver.run_trial(command(self.trial_s, assisted=False))
        assert result.completed and np.all(result.samples.torque == 0)

    def test_emergency_stop_from_the_callback_ends_the_trial(self, driver: DeviceDriver
                                                             ) -> None:
        faults: list[Fault] = []
        driver.add_fault_listener(faults.append)

        def on_block(_block: SampleBlock) -> None:
            if not faults:
                driver.emergency_stop("operator pressed stop")

        result = driver.run_trial(command(2 * self.trial_s), on_block)
        assert not result.completed and "emergency_stop" in (result.fault or "")
        assert result.diagnostics["fault"]["kind"] == "emergency_stop"
        assert faults[0].source == "operator" and driver.faulted
        assert not driver.run_trial(command(self.trial_s)).completed
        driver.arm()
        assert driver.run_trial(command(self.trial_s)).completed

    def test_a_rejected_trial_passes_through_and_is_no_fault(self, driver: DeviceDriver
                                                             ) -> None:
        def on_block(_block: SampleBlock) -> None:
            raise TrialRejected("d1/test")

        with pytest.raises(TrialRejected):
            driver.run_trial(command(self.trial_s), on_block)
        assert not driver.faulted and driver.run_trial(command(self.trial_s)).completed

    # -- state and life -------------------------------------------------------------------
    def test_state_is_json_and_restores_in_a_new_driver(self, driver: DeviceDriver) -> None:
        driver.run_trial(command(self.trial_s))
        driver.rest(60.0)
        state = json.loads(json.dumps(driver.state()))
        other = self.make_driver()
        try:
            other.start_day(1, state)
            other.start_day(2, state)
            assert other.run_trial(command(self.trial_s)).completed
        finally:
            other.close()

    def test_rest_returns_at_once(self, driver: DeviceDriver) -> None:
        start = time.perf_counter()
        driver.rest(300.0)
        assert time.perf_counter() - start < 30.0  # a tenth of the rest: it did not wait

    def test_safe_state_and_close_are_always_safe(self) -> None:
        d = self.make_driver()
        d.safe_state()
        d.safe_state()
        d.close()
        d.close()

    # -- streaming drivers ------------------------------------------------------------
    def test_emergency_stop_from_another_thread(self, driver: DeviceDriver) -> None:
        if not self.streaming:
            pytest.skip("the driver does not stream")
        stopped_at: list[float] = []

        def stop() -> None:
            stopped_at.append(time.perf_counter())
            driver.emergency_stop("stop button", source="operator")

        timer = threading.Timer(0.2, stop)
        timer.start()
        result = driver.run_trial(command(60.0))  # ends at the stop, whatever the pacing
        ended = time.perf_counter()
        timer.join()
        assert not result.completed and "emergency_stop" in (result.fault or "")
        assert ended - stopped_at[0] < self.stop_within_s

    def test_the_watchdog_supervises_the_loop(self, driver: DeviceDriver) -> None:
        if not self.streaming:
            pytest.skip("the driver does not stream")
        assert driver.watchdog is not None
        assert driver.run_trial(command(self.trial_s)).completed
        assert driver.watchdog.tripped is None

    def test_torque_ramps_up_after_re_arming(self, driver: DeviceDriver) -> None:
        if not self.streaming:
            pytest.skip("the driver does not stream")
        driver.emergency_stop("test")
        driver.arm()
        result = driver.run_trial(command(self.trial_s))
        limits = driver.context.limits
        t, torque = result.samples.time_s, np.abs(result.samples.torque).max(axis=(1, 2))
        early = t < min(limits.ramp_s, self.trial_s)
        assert result.completed
        assert np.all(torque[early] <= limits.max_torque * (t[early] + 0.02) / limits.ramp_s)

    # -- the safe-state contract ------------------------------------------------------
    def test_the_safe_state_is_no_fault_and_trials_go_on(self, driver: DeviceDriver) -> None:
        driver.safe_state()
        driver.safe_state()
        assert not driver.faulted
        result = driver.run_trial(command(self.trial_s))
        assert result.completed and np.abs(result.samples.torque).max() > 0

    def test_every_re_arm_restores_every_guard(self, driver: DeviceDriver) -> None:
        faults: list[Fault] = []
        driver.add_fault_listener(faults.append)
        for cycle in range(3):
            driver.emergency_stop(f"stop {cycle + 1}")
            assert driver.faulted and not driver.run_trial(command(self.trial_s)).completed
            driver.arm()
            if driver.watchdog is not None:  # a stall in the watchdog's own time, caught
                assert driver.watchdog.tripped is None  # like the first one after a re-arm
                stalled = driver.watchdog.check(now=driver.watchdog.now() + 60.0)
                assert stalled is not None and stalled.kind == FaultKind.loop_stalled
                assert driver.faulted
                driver.arm()
            assert driver.run_trial(command(self.trial_s)).completed
        expected = [FaultKind.emergency_stop] + (
            [FaultKind.loop_stalled] if driver.watchdog is not None else [])
        assert [f.kind for f in faults] == expected * 3

    def test_after_a_fault_only_the_safe_state_reaches_the_device(self, driver: DeviceDriver
                                                                  ) -> None:
        monitor = self.command_monitor(driver)
        if monitor is None:
            pytest.skip("the conformance subclass cannot watch this driver's wire")
        try:
            marks: list[int] = []

            def on_block(_block: SampleBlock) -> None:
                if not marks:
                    marks.append(len(monitor.commands()))
                    driver.emergency_stop("stop during the trial")

            result = driver.run_trial(command(4 * self.trial_s), on_block)
            assert not result.completed and marks
            driver.safe_state()  # what the engine does next must not bring torque back
            assert not driver.run_trial(command(self.trial_s)).completed
            time.sleep(0.1)  # (a streaming driver's loop runs on meanwhile)
            after = monitor.commands()[marks[0]:]
            first = next(i for i, c in enumerate(after) if c.safe)
            tail = after[first:]
            assert {c.joint for c in tail if c.kind == "torque"} == {0, 1, 2, 3}
            assert all(c.safe for c in tail), [c for c in tail if not c.safe][:5]
            seen = len(monitor.commands())
            driver.arm()
            assert driver.run_trial(command(self.trial_s)).completed
            live = [c for c in monitor.commands()[seen:] if c.kind == "torque" and c.torque]
            assert live  # torque is commanded again after the re-arm
        finally:
            monitor.close()
