"""A simulated exoskeleton firmware node on a python-can bus, with the virtual participant.

It answers like a device of the generic layout (docs/can.md): joint-state frames every
period (real time) or on each ``Sync`` (lock-step), its heartbeat, latched faults with a
``Fault`` frame, its own command timeout and host-heartbeat timeout, and the emergency
stop. It keeps the device's side of the safe-state contract (docs/can.md §4): every frame
received is handled before the next period, and a zero-torque command (``Enable`` = 0 or
``Torque`` = 0) is applied whatever its ``Counter`` — only commands asking for torque are
refused as stale. Its command timeout counts its own periods; in lock-step the
host-heartbeat timeout does too, and it sends its heartbeat every heartbeat period of
device time as well as of wall time, so a busy machine (which slows host and device
alike) trips neither side. The human inside is the simulator's own participant model
(:class:`hilo_protocol.sim.TrialSimulation`, driven open loop): each period it holds the
torque the host sent, as a torque-controlled joint does with a command, and the
participant advances one sample — the very arithmetic of ``device=sim``. What the
simulator knows and a bus does not carry (the walk's random seed, its planned duration,
and the stiffness the participant feels) comes through :meth:`SimulatedFirmware.prepare_trial`,
a simulator's side channel. Past the planned duration the participant stands still.

For rehearsing failures it injects faults (:class:`FirmwareFaults`): frames it sends
lost, duplicated or delayed, frames it receives lost, silence after a while, error
frames; and :meth:`press_estop` is its emergency-stop button.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import can
import numpy as np

from hilo_protocol.drivers.can.layout import DEVICE_STATES, Layout, is_safe_state_command
from hilo_protocol.drivers.can.options import FirmwareFaults, FirmwareOptions
from hilo_protocol.reference_path import ReferencePath
from hilo_protocol.sim import (
    DEFAULT_MODEL,
    PathTables,
    SimState,
    TrialSimulation,
    draw_participant,
    overnight_update,
    rest_update,
)

log = logging.getLogger(__name__)

#: Planned duration (s) of a walk the host did not announce with ``prepare_trial``.
DEFAULT_WALK_S = 60.0
#: Fault codes the firmware latches (the generic layout's ``Fault.Code``).
COMMAND_TIMEOUT, HOST_HEARTBEAT_TIMEOUT, OVER_TORQUE, EMERGENCY_STOP = 1, 2, 4, 5
_STATE_CODES = {v: k for k, v in DEVICE_STATES.items()}


class SimulatedFirmware:
    """The device side of the bus; a thread of its own (:meth:`start`, :meth:`stop`)."""

    def __init__(self, layout: Layout, bus: can.BusABC, *, participant_seed: int,
                 path: ReferencePath, trained_index: int, rate_hz: float, max_torque: float,
                 lockstep: bool, options: FirmwareOptions,
                 heartbeat_period_s: float, participant_model: str = DEFAULT_MODEL) -> None:
        self.layout = layout
        self.bus = bus
        self.participant = draw_participant(participant_seed, participant_model)
        self.path = path
        self.tables = PathTables.cached(path)
        self.trained = trained_index
        self.rate = float(rate_hz)
        self.max_torque = max_torque
        self.lockstep = lockstep
        self.options = options
        self.faults: FirmwareFaults = options.faults
        self.heartbeat_period_s = heartbeat_period_s
        self.model_state = SimState()
        self.rng = np.random.default_rng(options.faults.seed)
        self.modulus = layout.counter_modulus or 256
        self.timeout_ticks = max(math.ceil(options.command_timeout_s * self.rate), 1)
        # lock-step: the host-heartbeat timeout and the heartbeat in device periods too
        self.heartbeat_timeout_ticks = max(
            math.ceil(options.host_heartbeat_timeout_s * self.rate), 1)
        self.heartbeat_ticks = max(round(heartbeat_period_s * self.rate), 1)
        self.last_host_heartbeat_tick = 0
        self.route = {(fid, c.extended): (role, i) for role, c in layout.codecs.items()
                      if c is not None for i, fid in enumerate(c.frame_ids)}
        self.counter = 0
        self.tick_count = 0
        self.enabled = False
        self.fault_code: int | None = None
        self.latched_tick: int | None = None  # the period the fault latched in
        self.estop_pressed = False
        self.silent = False
        self.command = np.zeros(4)
        self.last_command_tick = np.zeros(4, dtype=int)
        self.applied = np.zeros((2, 2))
        self.velocity = np.zeros((2, 2))
        self.angle = np.stack([path.at_phase(np.array([0.0, 0.5]))[i] for i in (0, 1)])
        self.legs: TrialSimulation | None = None
        self._prepared: TrialSimulation | None = None
        self._walks = 0
        self.stats = dict.fromkeys(("commands", "safe_state_commands", "stale_commands",
                                    "over_limit", "sent",
                                    "dropped", "duplicated", "delayed", "dropped_received",
                                    "error_frames"), 0)
        self.silent_since: float | None = None
        self.max_command = 0.0
        self._delayed: list[tuple[float, int, can.Message]] = []
        #: Frames received and not yet handled (``faults.receive_delay_s``): (due, frame).
        self._inbox: collections.deque[tuple[float, can.Message]] = collections.deque()
        self._order = itertools.count()
        self._lock = threading.RLock()
        self._idle = threading.Event()
        self._idle.set()
        self._stop = threading.Event()
        self.last_host_heartbeat = time.perf_counter()
        self.thread = threading.Thread(target=self._main, name="hilo-can-firmware", daemon=True)

    # -- life and the operator's side -------------------------------------------------
    def start(self) -> None:
        """Start answering (the participant's compiled model is loaded first)."""
        self._walk(0, 2.0 / self.rate, np.zeros((2, 2))).step(np.zeros((2, 2)))
        self.thread.start()

    def stop(self) -> None:
        """Stop the thread (the bus is the caller's to shut down)."""
        self._stop.set()
        if self.thread.is_alive():
            self.thread.join(timeout=1.0)

    def prepare_trial(self, seed: int, duration_s: float = DEFAULT_WALK_S,
                      stiffness: np.ndarray | None = None) -> None:
        """The next walk's randomness, planned duration and the stiffness (2, 2) the
        participant feels (a simulator's side channel, not a frame)."""
        felt = np.zeros((2, 2)) if stiffness is None else np.asarray(stiffness, dtype=float)
        # built here, on the caller's thread (between walks: the state is final), so the
        # device answers its enable at once
        walk = self._walk(int(seed), float(duration_s), felt)
        with self._lock:
            self._prepared = walk

    def _walk(self, seed: int, duration_s: float, felt: np.ndarray) -> TrialSimulation:
        return TrialSimulation(self.participant, self.tables, None, self.max_torque, self.rate,
                               self.trained, felt.reshape(2, 2), True, duration_s, seed,
                               self.model_state)

    def wait_idle(self, timeout: float = 1.0) -> bool:
        """Wait until the device has processed a disable (its walk's state is final)."""
        return self._idle.wait(timeout)

    def is_alive(self) -> bool:
        """Whether the device's thread still answers frames."""
        return self.thread.is_alive()

    def press_estop(self) -> None:
        """The device's emergency-stop button."""
        with self._lock:
            self.estop_pressed = True
            self._latch(EMERGENCY_STOP, 0)
            self._send(self.layout.frame("emergency_stop", source=1))

    def release_estop(self) -> None:
        """Release the button (the fault stays latched until the host clears it)."""
        self.estop_pressed = False

    def set_faults(self, faults: FirmwareFaults) -> None:
        """Inject these faults from now on (device time restarts for ``silent_after_s``)."""
        with self._lock:
            self.faults = faults
            self.silent = False
            self.silent_since = None
            self.tick_count = 0

    def start_day(self, day: int, state: dict[str, Any] | None) -> None:
        """Restore the participant's state (overnight if a new day)."""
        if not state:
            self.model_state = SimState(day=int(day))
            return
        restored = SimState.from_dict(state)
        if day > restored.day:
            restored = overnight_update(restored, int(day) - restored.day)
        self.model_state = restored

    def rest(self, duration_s: float) -> None:
        """The participant rests."""
        self.model_state = rest_update(self.model_state, self.participant, duration_s)

    # -- the thread ---------------------------------------------------------------------
    def _main(self) -> None:
        period = 1.0 / self.rate
        next_tick = time.perf_counter() + period
        next_heartbeat = time.perf_counter()
        try:
            while not self._stop.is_set():
                now = time.perf_counter()
                due = [now + 0.02, next_heartbeat]
                if not self.lockstep:
                    due.append(next_tick)
                if self._delayed:
                    due.append(self._delayed[0][0])
                if self._inbox:
                    due.append(self._inbox[0][0])
                msg = self.bus.recv(max(min(due) - now, 0.0))
                now = time.perf_counter()
                with self._lock:
                    latency = self.faults.receive_delay_s
                    while msg is not None:  # every frame received before the next period
                        if latency:
                            self._inbox.append((now + latency, msg))
                        else:
                            self._receive(msg, now)
                        msg = self.bus.recv(0.0)
                    while self._inbox and self._inbox[0][0] <= now:
                        self._receive(self._inbox.popleft()[1], now)
                    self._flush_delayed(now)
                    if not self.lockstep and now >= next_tick:
                        self._tick()
                        next_tick = max(next_tick + period, now - period)
                    if now >= next_heartbeat:
                        self._heartbeat()
                        next_heartbeat = max(next_heartbeat + self.heartbeat_period_s, now)
                    if (not self.lockstep and self.enabled and self.fault_code is None and
                            now - self.last_host_heartbeat > self.options.host_heartbeat_timeout_s):
                        self._latch(HOST_HEARTBEAT_TIMEOUT, 0)  # (lock-step: in _tick)
        except Exception:
            log.exception("simulated firmware crashed (it falls silent)")

    def _receive(self, msg: can.Message, now: float) -> None:
        if msg.is_error_frame:
            return
        route = self.route.get((msg.arbitration_id, msg.is_extended_id))
        if route is None:
            return
        if self.faults.drop_commands and self.rng.random() < self.faults.drop_commands:
            self.stats["dropped_received"] += 1
            return
        role, index = route
        codec = self.layout.codecs[role]
        assert codec is not None
        f = codec.decode(msg.data)
        if role == "torque_command":
            self._command(index, f)
        elif role == "control":
            if f.get("clear_fault") and not self.estop_pressed:
                self.fault_code = None
            if f.get("enable"):
                self._enable()
            else:
                self._disable()
        elif role == "sync" and self.lockstep and self.enabled:
            c = int(f.get("counter", self.counter))
            if c == self.counter or not self.layout.joint_state.has("counter"):
                self._tick()
            elif (self.counter - c) % self.modulus == 1:
                self._send_states()  # the host lost our states: send them again
        elif role == "host_heartbeat":
            self.last_host_heartbeat = now
            self.last_host_heartbeat_tick = self.tick_count
        elif role == "emergency_stop":
            self._latch(EMERGENCY_STOP, 0)

    def _command(self, joint: int, f: dict[str, float]) -> None:
        torque = f.get("torque", 0.0)
        self.stats["commands"] += 1
        if is_safe_state_command(f):  # zero torque: never stale, never refused (docs/can.md §4)
            self.stats["safe_state_commands"] += 1
            self.command[joint] = 0.0
            self.last_command_tick[joint] = self.tick_count
            return
        if "counter" in f and self.layout.joint_state.has("counter") and (
                (self.counter - int(f["counter"])) % self.modulus > self.timeout_ticks):
            self.stats["stale_commands"] += 1  # answers states too old: as if missing
            return
        self.max_command = max(self.max_command, abs(torque))
        if not abs(torque) <= self.max_torque * (1 + 1e-6):
            self.stats["over_limit"] += 1
            self._latch(OVER_TORQUE, self.layout.joint_ids[joint])
        self.command[joint] = torque if f.get("enable", 1.0) else 0.0
        self.last_command_tick[joint] = self.tick_count

    def _enable(self) -> None:
        if self.fault_code is not None:
            self._send_fault()
            return
        if not self.enabled:
            self.enabled = True
            self._idle.clear()
            self.last_command_tick[:] = self.tick_count
            self.last_host_heartbeat = time.perf_counter()
            self.last_host_heartbeat_tick = self.tick_count
            legs, self._prepared = self._prepared, None
            if legs is None:  # not announced: a walk of DEFAULT_WALK_S, no felt stiffness
                seed = hash((self.participant.seed, self._walks)) & 0x7FFFFFFF
                legs = self._walk(seed, DEFAULT_WALK_S, np.zeros((2, 2)))
            self.legs = legs
            self.angle = self.legs.pose
        if self.lockstep:
            self._send_states()

    def _disable(self) -> None:
        if self.enabled:
            log.info("simulated firmware disabled by the host (zero torque)")
        self.enabled = False
        self.command[:] = 0.0
        if self.legs is not None:
            self.model_state = self.legs.finish()
            self.legs = None
            self._walks += 1
        self.velocity = np.zeros((2, 2))
        self._idle.set()

    def _latch(self, code: int, joint: int) -> None:
        if self.fault_code is None:
            self.fault_code = code
            self.latched_tick = self.tick_count
            self.command[:] = 0.0
            log.info("simulated firmware latched fault %s", self.layout.fault_codes.get(code))
            self._send_fault(joint)

    def _send_fault(self, joint: int = 0) -> None:
        self._send(self.layout.frame("fault", code=self.fault_code or 0, joint=joint, detail=0))

    # -- one period ---------------------------------------------------------------------
    def _tick(self) -> None:
        self.tick_count += 1
        torque = np.zeros(4)
        if (self.lockstep and self.enabled and self.fault_code is None and self.tick_count
                - self.last_host_heartbeat_tick > self.heartbeat_timeout_ticks):
            self._latch(HOST_HEARTBEAT_TIMEOUT, 0)  # lock-step: in device periods
        if self.enabled and self.fault_code is None:
            late = self.tick_count - self.last_command_tick > self.timeout_ticks
            if late.any():
                self._latch(COMMAND_TIMEOUT, self.layout.joint_ids[int(np.argmax(late))])
            else:
                torque = np.clip(self.command, -self.max_torque, self.max_torque)
        self.applied = torque.reshape(2, 2)
        if self.legs is not None and self.enabled:
            before = self.angle
            self.angle = self.legs.step(self.applied)
            self.velocity = (self.angle - before) * self.rate
        self.counter = (self.counter + 1) % self.modulus
        self._send_states()
        f = self.faults
        if f.error_frames and self.rng.random() < f.error_frames:
            self.stats["error_frames"] += 1
            self._send(can.Message(is_error_frame=True, arbitration_id=0, data=b""))
        if self.lockstep and self.tick_count % self.heartbeat_ticks == 0:
            self._heartbeat()  # every heartbeat period of device time, too

    def _send_states(self) -> None:
        codec = self.layout.joint_state
        status = {"enabled": float(self.enabled and self.fault_code is None),
                  "faulted": float(self.fault_code is not None),
                  "estopped": float(self.fault_code == EMERGENCY_STOP)}
        for j in range(4):
            leg, joint = divmod(j, 2)
            self._send(codec.encode({"angle": float(self.angle[leg, joint]),
                                     "velocity": float(self.velocity[leg, joint]),
                                     "torque": float(self.applied[leg, joint]),
                                     "counter": float(self.counter), **status}, j))

    def _heartbeat(self) -> None:
        state = "estopped" if self.fault_code == EMERGENCY_STOP else "faulted" if (
            self.fault_code is not None) else "enabled" if self.enabled else "disabled"
        self._send(self.layout.frame("device_heartbeat", state=_STATE_CODES[state],
                                     counter=self.tick_count % 256))

    # -- the wire, with injected faults ------------------------------------------------
    def _send(self, msg: can.Message | None) -> None:
        f = self.faults
        if (f.silent_after_s is not None and not self.silent
                and self.tick_count / self.rate >= f.silent_after_s):
            self.silent = True
            self.silent_since = time.perf_counter()
        if msg is None or self.silent:
            return
        if f.drop and self.rng.random() < f.drop:
            self.stats["dropped"] += 1
            return
        if f.delay and self.rng.random() < f.delay:
            self.stats["delayed"] += 1
            heapq.heappush(self._delayed, (time.perf_counter() + f.delay_s, next(self._order),
                                           msg))
            return
        self._put(msg)
        if f.duplicate and self.rng.random() < f.duplicate:
            self.stats["duplicated"] += 1
            self._put(msg)

    def _put(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
            self.stats["sent"] += 1
        except can.CanError as exc:
            log.warning("simulated firmware could not send: %s", exc)

    def _flush_delayed(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            _, _, msg = heapq.heappop(self._delayed)
            if not self.silent:
                self._put(msg)


class _Settling(Protocol):
    def wait_idle(self, timeout: float = 1.0) -> bool: ...

    def is_alive(self) -> bool: ...


#: After a trial, how long the simulated device gets to process the host's disable
#: before it is sent again (wall seconds), and the longest wait in all: a hang guard, not
#: a deadline. The walk's state is final only once the device has processed the disable,
#: and the next walk (:meth:`SimulatedFirmware.prepare_trial`), a rest and a new day start
#: from it; a busy machine must only delay that (a wait that gave up after 1 s let a
#: starved device's late disable overwrite the state set meanwhile: CI, a lock-step
#: trial's cost differed from the simulator's by 0.5 %).
SETTLE_RESEND_S = 0.25
SETTLE_GUARD_S = 30.0


def settle(firmware: _Settling, disable_again: Callable[[], None] | None = None) -> bool:
    """Wait until the simulated device has processed the disable after a trial, sending it
    again every :data:`SETTLE_RESEND_S` (``disable_again``: a frame may have been dropped);
    False, with a warning, if it has not within :data:`SETTLE_GUARD_S` or its thread or
    process has ended."""
    deadline = time.monotonic() + SETTLE_GUARD_S
    while not firmware.wait_idle(SETTLE_RESEND_S):
        if time.monotonic() >= deadline or not firmware.is_alive():
            log.warning("the simulated device did not process the disable within %g s; "
                        "its participant's state may be stale", SETTLE_GUARD_S)
            return False
        if disable_again is not None:
            disable_again()
    return True
