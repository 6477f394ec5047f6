"""Building CAN driver contexts from the shipped profile, each test on a bus of its own;
and a bus monitor decoding every frame with cantools from the shipped DBC."""

from __future__ import annotations

import copy
import itertools
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import cantools
import numpy as np
from omegaconf import OmegaConf

from hilo_protocol.clock import SimulatedClock, WallClock
from hilo_protocol.config.schema import DeviceLimitsConfig
from hilo_protocol.controller import ControllerSettings
from hilo_protocol.core_types import TrialCommand
from hilo_protocol.device_context import DeviceContext, DeviceLimits
from hilo_protocol.reference_path import NORMATIVE_FOURIER, path_from_fourier
from hilo_protocol.resources import devices_dir

PATH = path_from_fourier(NORMATIVE_FOURIER, 1000)
CONTROLLER = ControllerSettings(math.radians(1.0), 10.0, 40.0)
_channels = itertools.count()


def profile() -> dict[str, Any]:
    """devices/exo_h3.yaml as plain containers."""
    return OmegaConf.to_container(OmegaConf.load(devices_dir() / "exo_h3.yaml"))  # type: ignore[return-value]


def merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``extra`` merged in, nested mappings merged key by key."""
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def limits(**overrides: Any) -> DeviceLimits:
    """The profile's limits, with overrides (config keys, degrees)."""
    cfg = DeviceLimitsConfig(**{**profile()["limits"], **overrides})
    return DeviceLimits.from_config(cfg)


#: Real-time timeouts long enough that a machine saturated by other work does not fault
#: first (a test of what happens, not of how fast; the shipped timings are checked by the
#: slow tests and measured by bench/bench_can_loop.py). Lock-step needs none of this: its
#: timeouts count device periods.
PATIENT_LIMITS: dict[str, Any] = {"state_timeout_s": 2.0, "loop_timeout_s": 1.5}
PATIENT_OPTIONS: dict[str, Any] = {
    "heartbeat_timeout_s": 3.0,
    "simulated_firmware": {"command_timeout_s": 2.0, "host_heartbeat_timeout_s": 3.0}}


def can_context(realtime: bool = False, rate_hz: float = 100.0, seed: int = 1,
                limit_overrides: dict[str, Any] | None = None, patient: bool = False,
                **options: Any) -> DeviceContext:
    """A context for the ``can`` driver on a fresh virtual channel (``patient``: the
    timeouts of :data:`PATIENT_LIMITS` and :data:`PATIENT_OPTIONS` unless overridden)."""
    if patient:
        limit_overrides = {**PATIENT_LIMITS, **(limit_overrides or {})}
        options = merge(PATIENT_OPTIONS, options)
    opts = merge(profile()["options"], {"channel": f"hilo-test-{os.getpid()}-{next(_channels)}",
                                        **options})
    return DeviceContext(
        participant_id=f"S{seed}", participant_seed=seed, trained_leg="left",
        reference_path=PATH, controller=CONTROLLER, limits=limits(**(limit_overrides or {})),
        rate_hz=rate_hz, clock=WallClock() if realtime else SimulatedClock(),
        realtime=realtime, options=opts)


def fake_context(**options: Any) -> DeviceContext:
    """A context for drivers without options (fake, sim)."""
    return DeviceContext(participant_id="S1", participant_seed=1, trained_leg="left",
                         reference_path=PATH, controller=CONTROLLER, limits=limits(),
                         rate_hz=100.0, clock=SimulatedClock(), options=options)


def command(duration_s: float = 1.0, k: float = 200.0, assisted: bool = True, seed: int = 7,
            step_id: str = "d1/test") -> TrialCommand:
    """A trial command with stiffness ``k`` on the trained (left) leg, 50 on the other."""
    stiffness = np.array([[k, k], [50.0, 50.0]])
    return TrialCommand(step_id, duration_s, stiffness, assisted, seed)


# -- the bus as a logger sees it, decoded independently of the driver ---------------------
#: The shipped DBC, read with cantools here rather than through the driver's Layout.
DBC = cantools.database.load_file(str(devices_dir() / "exo_h3.dbc"))
#: Messages with one frame per joint: the message's id + joint id 1..4.
PER_JOINT_MESSAGES = ("JointState", "TorqueCommand")


@dataclass(frozen=True)
class Seen:
    """One frame on the bus: its place in the order seen, message, joint and signals."""

    index: int
    message: str  # the DBC message name: "TorqueCommand", "Control", "JointState", ...
    joint: int | None  # 0..3 (left hip, left knee, right hip, right knee) for per-joint ones
    signals: dict[str, float]

    @property
    def is_safe_state(self) -> bool:
        """A frame of the safe state: TorqueCommand(Torque=0, Enable=0), Control(Enable=0)."""
        if self.message == "TorqueCommand":
            return self.signals["Torque"] == 0 and self.signals["Enable"] == 0
        if self.message == "Control":
            return self.signals["Enable"] == 0
        return False

    @property
    def is_command(self) -> bool:
        """A frame that tells the device what torque to apply, or to enable or disable."""
        return self.message in ("TorqueCommand", "Control", "Sync")


class BusMonitor:
    """A listener on a channel (virtual by default) decoding every frame with cantools
    from the shipped DBC, with the generic layout's ids."""

    def __init__(self, channel: str, interface: str = "virtual") -> None:
        self.bus = can.Bus(interface=interface, channel=channel)
        self.seen: list[Seen] = []
        self._routes: dict[int, tuple[Any, int | None]] = {}
        for message in DBC.messages:
            if message.name in PER_JOINT_MESSAGES:
                for joint in range(4):
                    self._routes[message.frame_id + joint + 1] = (message, joint)
            else:
                self._routes[message.frame_id] = (message, None)

    def poll(self) -> list[Seen]:
        """Every frame seen so far (the new ones decoded now), in order."""
        while (msg := self.bus.recv(0.0)) is not None:
            self._decode(msg)
        return list(self.seen)

    def wait_for(self, found: Callable[[Seen], bool], timeout: float = 10.0) -> Seen:
        """The first frame from now on for which ``found`` is true (a hang guard, not a
        deadline: AssertionError after ``timeout`` seconds)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            msg = self.bus.recv(0.05)
            seen = None if msg is None else self._decode(msg)
            if seen is not None and found(seen):
                return seen
        raise AssertionError("the expected frame never came")

    def _decode(self, msg: can.Message) -> Seen | None:
        route = self._routes.get(msg.arbitration_id)
        if route is None or msg.is_error_frame:
            return None
        message, joint = route
        signals = message.decode(bytes(msg.data), decode_choices=False, scaling=True)
        seen = Seen(len(self.seen), message.name, joint,
                    {k: float(v) for k, v in signals.items()})
        self.seen.append(seen)
        return seen

    def close(self) -> None:
        """Leave the channel."""
        self.bus.shutdown()
