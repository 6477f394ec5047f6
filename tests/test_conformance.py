"""The driver conformance suite, run against every shipped driver (and a real bus)."""

from __future__ import annotations

import os

import can
import pytest

from hilo_protocol.drivers.base import DeviceDriver
from hilo_protocol.drivers.can import CanExoskeleton
from hilo_protocol.drivers.can.isolated import IsolatedCan
from hilo_protocol.drivers.sim import SimulatedExoskeleton
from hilo_protocol.testing.can_wire import CanWire
from hilo_protocol.testing.driver import CommandMonitor, DriverConformance
from tests.can_helpers import can_context, command, fake_context
from tests.fakes import FakeExoskeleton


class CanConformance(DriverConformance):
    """The CAN driver: streaming, its wire watched on the same channel by the packaged
    monitor (a second python-can node decoding with cantools from the profile's DBC)."""

    streaming = True

    def command_monitor(self, driver: DeviceDriver) -> CommandMonitor | None:
        assert isinstance(driver, CanExoskeleton)
        try:
            return CanWire(driver.context.options)
        except (can.CanError, OSError, ValueError) as exc:  # no second handle on this one
            pytest.skip(f"cannot watch {driver.options.interface} {driver.options.channel}: "
                        f"{exc}")


class TestFakeDriver(DriverConformance):
    """The engine tests' fake."""

    def make_driver(self) -> DeviceDriver:
        return FakeExoskeleton(fake_context())


class TestSimDriver(DriverConformance):
    """The simulator."""

    def make_driver(self) -> DeviceDriver:
        return SimulatedExoskeleton(fake_context(block_s=0.25))


class TestCanLockstep(CanConformance):
    """The CAN driver with the simulated firmware, lock-step on the virtual bus."""

    def make_driver(self) -> DeviceDriver:
        return CanExoskeleton(can_context(block_s=0.25))


class TestCanRealtime(CanConformance):
    """The CAN driver with the simulated firmware, in real time on the virtual bus, with
    timeouts a machine busy with other work does not reach (the shipped ones: below)."""

    trial_s = 0.5

    def make_driver(self) -> DeviceDriver:
        return CanExoskeleton(can_context(realtime=True, patient=True, block_s=0.1))


@pytest.mark.alone
@pytest.mark.slow
class TestCanRealtimeShippedTimings(CanConformance):
    """The same with the shipped profile's timeouts and a tight stop (CI's slow stage)."""

    trial_s = 0.5
    stop_within_s = 0.3

    def make_driver(self) -> DeviceDriver:
        return CanExoskeleton(can_context(realtime=True, block_s=0.1))


@pytest.mark.alone
@pytest.mark.slow
class TestCanIsolated(DriverConformance):
    """The CAN driver with its loop in a process of its own (real time, the default there)
    and the simulated firmware in another, on a socket bus; the envelope, watchdog,
    emergency stop and ramp in the loop's process. Its wire is not watchable from here."""

    streaming = True
    trial_s = 0.5

    def make_driver(self) -> DeviceDriver:
        return IsolatedCan(can_context(realtime=True, patient=True, block_s=0.1))

    def test_the_watchdog_supervises_the_loop(self, driver: DeviceDriver) -> None:
        assert isinstance(driver, IsolatedCan)  # the watchdog is in the loop's process
        assert driver.run_trial(command(self.trial_s)).completed
        assert driver.process.is_alive() and not driver.faulted


@pytest.mark.hardware
class TestCanHardware(CanConformance):
    """A real bus and device: HILO_CAN_INTERFACE, HILO_CAN_CHANNEL (and HILO_CAN_BITRATE).

    The wire is watched through a second handle on the channel (socketcan sees the
    host's own frames that way; interfaces that do not need a logger of their own).
    """

    trial_s = 2.0
    stop_within_s = 0.3

    def make_driver(self) -> DeviceDriver:
        interface = os.environ.get("HILO_CAN_INTERFACE")
        if not interface:
            pytest.skip("set HILO_CAN_INTERFACE and HILO_CAN_CHANNEL to run on hardware")
        return CanExoskeleton(can_context(
            realtime=True, interface=interface, channel=os.environ.get("HILO_CAN_CHANNEL", "can0"),
            bitrate=int(os.environ.get("HILO_CAN_BITRATE", "1000000")),
            simulated_firmware={"enabled": False}))
