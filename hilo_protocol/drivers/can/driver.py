"""``driver: can`` — an exoskeleton over CAN (python-can), the path controller on the host.

The transport only: the safety envelope (limits, ramp, fault latch, watchdogs, emergency
stop) is the base class's (:class:`~hilo_protocol.drivers.base.DeviceDriver`). The profile
(``device.options``, :mod:`~hilo_protocol.drivers.can.options`) names the python-can
interface, channel and bitrate, the message database and the ids; with
``simulated_firmware.enabled`` the driver starts a
:class:`~hilo_protocol.drivers.can.firmware.SimulatedFirmware` node on the same bus, so
the whole protocol runs over CAN without hardware (python-can's ``virtual`` interface,
or ``socketcan`` on a ``vcan`` device).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from typing import Any

import can
import numpy as np

from hilo_protocol.controller import damping
from hilo_protocol.drivers.base import (
    BlockCallback,
    DeviceContext,
    DeviceDriver,
    DeviceLimits,
    SampleBlock,
    TrialAborted,
    TrialCommand,
    TrialResult,
)
from hilo_protocol.drivers.can.control import HostController
from hilo_protocol.drivers.can.firmware import SETTLE_GUARD_S, SimulatedFirmware, settle
from hilo_protocol.drivers.can.layout import Layout
from hilo_protocol.drivers.can.loop import HostLoop, TrialRun
from hilo_protocol.drivers.can.options import CanOptions, Isolation, parse_options
from hilo_protocol.drivers.can.personality import check_personality, firmware_class
from hilo_protocol.drivers.safety import Fault, FaultKind, SafetyState
from hilo_protocol.errors import DeviceFault, UserError

#: The simulated firmware's participant model, journaled with its state: 2 = the
#: simulator's own model (hilo_protocol.sim), driven open loop.
FIRMWARE_MODEL_VERSION = 2

log = logging.getLogger(__name__)

#: Longest a send may block (interfaces that support a send timeout).
SEND_TIMEOUT_S = 0.01
#: Longest the safe state waits for a frame already inside the interface's send to leave,
#: so that it goes out before the safe state's frames (after that it sends regardless).
SAFE_STATE_WAIT_S = 0.05
#: Device rates the host loop supports.
RATE_RANGE_HZ = (10.0, 2000.0)


def check_firmware_state(driver: str, state: dict[str, Any] | None) -> None:
    """Refuse a journaled simulated-firmware state of another participant model."""
    recorded = (state or {}).get("firmware")
    version = (state or {}).get("firmware_model", 1)
    if recorded and version != FIRMWARE_MODEL_VERSION:
        raise UserError(f"{driver} driver: this participant's journal holds the "
                        f"simulated firmware's participant of an earlier release (model "
                        f"{version}, now {FIRMWARE_MODEL_VERSION}): the virtual "
                        "participant is now the simulator's own model, so its "
                        "recorded state cannot carry over — finish the study with "
                        "that release or start the participant again in a new data "
                        "folder")


class CanExoskeleton(DeviceDriver):
    """The ``can`` driver (see the module docstring and docs/can.md)."""

    name = "can"

    @classmethod
    def check_profile(cls, options: dict[str, Any], limits: DeviceLimits, realtime: bool,
                      rate_hz: float = 100.0) -> None:
        """Options, message database and limits fit together; real hardware in real time."""
        lo, hi = RATE_RANGE_HZ
        if not lo <= rate_hz <= hi:
            raise UserError(f"device.rate_hz: the CAN driver runs at {lo:g} to {hi:g} Hz, "
                            f"got {rate_hz:g}")
        parsed = parse_options(options, rate_hz)
        layout = Layout(parsed, limits)
        if parsed.simulated_firmware.enabled:
            check_personality(parsed.simulated_firmware.personality, layout)
        if parsed.isolation == Isolation.process and parsed.lockstep(realtime):
            raise UserError("device.options.isolation: process is for real time "
                            "(realtime=true or pacing: realtime); in lock-step the loop runs "
                            "as a thread, its timeouts in device periods (docs/can.md §10)")
        if not parsed.simulated_firmware.enabled and not realtime:
            raise UserError("device.options.simulated_firmware.enabled is false (real "
                            "hardware): run with realtime=true, so trials and breaks take "
                            "their real time")

    @classmethod
    def create(cls, context: DeviceContext) -> DeviceDriver:
        """The driver for ``context``: this class, or with ``isolation`` resolving to a
        process (real time, by default) the engine's side of a loop in a process of its
        own (:class:`~hilo_protocol.drivers.can.isolated.IsolatedCan`, docs/can.md §10)."""
        cls.check_profile(context.options, context.limits, context.realtime, context.rate_hz)
        if parse_options(context.options, context.rate_hz).isolated(context.realtime):
            from hilo_protocol.drivers.can.isolated import IsolatedCan
            return IsolatedCan(context)
        return cls(context)

    def __init__(self, context: DeviceContext, bus: can.BusABC | None = None) -> None:
        """``bus``: the bus to the device, already open (the loop's own process gets its
        end of a socket pair); None opens the profile's python-can interface."""
        super().__init__(context)
        self.check_profile(context.options, context.limits, context.realtime, context.rate_hz)
        self.options: CanOptions = parse_options(context.options, context.rate_hz)
        self.layout = Layout(self.options, context.limits)
        self.lockstep = self.options.lockstep(context.realtime)
        #: Held for one frame at a time: a live frame's check and send, or the safe state.
        self._wire_lock = threading.RLock()
        #: Set by every safe state: no live frame goes out (checked per frame, under the
        #: wire lock) until the next trial starts armed, i.e. after an explicit re-arm.
        self._safe_latched = False
        #: When this host last sent the device an emergency stop not yet cleared by a re-arm.
        self._estop_sent_at: float | None = None
        self.bus = bus if bus is not None else self._open_bus()
        self._firmware_bus: can.BusABC | None = None
        self.firmware: SimulatedFirmware | None = None
        self.loop = HostLoop(self, self.bus.recv, self.layout, self.lockstep)
        try:
            if self.options.simulated_firmware.enabled:
                self._start_firmware()
            watchdog = self._start_watchdog()
            if self.lockstep:  # simulated time is not wall time: a busy machine trips nothing
                watchdog.use_clock(self.loop.clock)
            self.loop.start()
            watchdog.supervise(self.loop.thread)
            self.send_start()
            self._connect()
        except BaseException:
            self._shutdown()
            raise

    # -- connection -----------------------------------------------------------------------
    def _open_bus(self) -> can.BusABC:
        o = self.options
        kwargs: dict[str, Any] = {"interface": o.interface, "channel": o.channel,
                                  "bitrate": o.bitrate, "receive_own_messages": False,
                                  **o.bus_kwargs}
        if o.fd:
            kwargs["fd"] = True
            if o.data_bitrate:
                kwargs["data_bitrate"] = o.data_bitrate
        try:
            return can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError, NotImplementedError,
                TypeError) as exc:
            raise UserError(f"device.options.interface: cannot open python-can interface "
                            f"{o.interface!r} channel {o.channel!r}: {exc}") from None

    def _start_firmware(self) -> None:
        ctx, o = self.context, self.options
        self._firmware_bus = can.Bus(interface=o.interface, channel=o.channel,
                                     bitrate=o.bitrate, receive_own_messages=False,
                                     **o.bus_kwargs)
        personality = o.simulated_firmware.personality
        firmware = SimulatedFirmware if personality == "generic" else firmware_class(
            personality)
        self.firmware = firmware(
            self.layout, self._firmware_bus, participant_seed=ctx.participant_seed,
            path=ctx.reference_path, trained_index=ctx.trained_index, rate_hz=ctx.rate_hz,
            max_torque=ctx.limits.max_torque,
            lockstep=self.lockstep, options=o.simulated_firmware,
            heartbeat_period_s=o.heartbeat_period_s, participant_model=ctx.participant_model)
        self.firmware.start()

    def _connect(self) -> None:
        """Wait for the device to be heard (heartbeat or joint states)."""
        o = self.options
        if self.lockstep and self.layout.codecs["device_heartbeat"] is None:
            return  # a lock-step device without heartbeat says nothing until stepped
        if not self.loop.device_heard.wait(o.connect_timeout_s):
            hb = self.layout.codecs["device_heartbeat"]
            what = (f"no {hb.message.name} ({hb.frame_ids[0]:#x})" if hb is not None
                    else "no joint state")
            raise UserError(f"the CAN device does not answer on python-can interface "
                            f"{o.interface!r} channel {o.channel!r} within "
                            f"{o.connect_timeout_s:g} s ({what}) — check power, cabling, "
                            f"bitrate ({o.bitrate}) and the ids in the profile "
                            "(device.options.connect_timeout_s sets the wait)")

    # -- sending --------------------------------------------------------------------------
    # A *live* frame lets the device apply torque: a torque command of a trial, Sync, and
    # Control(Enable=1). Each is checked on its own, just before it goes on the wire and
    # under the wire lock, against the safe-state latch, the envelope and the trial it
    # belongs to — so once a safe state has begun no live frame reaches the bus, even from
    # a sender that stalled in the middle of a tick's commands (docs/can.md §4). Heartbeats,
    # the emergency stop and the re-arm's Control(Enable=0, ClearFault=1) are not live.
    def send_frame(self, msg: can.Message | None, live: bool = False,
                   run: TrialRun | None = None) -> bool:
        """Send one frame (None: the profile has no such message); False if it failed or,
        for a ``live`` frame, was held back by the safe state."""
        if msg is None:
            return True
        return self._send(msg, live, run)

    def send_commands(self, frames: list[can.Message], run: TrialRun) -> bool:
        """Send a tick's torque commands, each only while ``run`` is the trial and nothing
        latched the safe state; False as soon as one is held back or fails."""
        return all(self._send(f, True, run) for f in frames)

    def send_sync(self, counter: int, run: TrialRun) -> bool:
        """Lock-step: step the device past the joint states with ``counter`` (live)."""
        return self.send_frame(self.layout.frame("sync", counter=counter), True, run)

    def send_control(self, enable: bool, clear_fault: bool = False,
                     run: TrialRun | None = None) -> bool:
        """Enable (live) or disable the device (Control frame, or a packed layout's
        enable / disable frames)."""
        return all(self.send_frame(msg, live=enable, run=run)
                   for msg in self.layout.control_frames(enable, clear_fault))

    def send_start(self) -> None:
        """The frames the device needs before it streams (a packed layout's ``start``)."""
        for msg in self.layout.start_frames():
            self.send_frame(msg)

    def _may_command(self, run: TrialRun | None) -> bool:
        """Whether a live frame may go now (call under the wire lock)."""
        return (not self._safe_latched and self.safety.state == SafetyState.armed
                and (run is None or self.loop.run is run))

    def _send(self, msg: can.Message, live: bool = False, run: TrialRun | None = None) -> bool:
        with self._wire_lock:
            if live and not self._may_command(run):
                return False
            try:
                self.bus.send(msg, timeout=SEND_TIMEOUT_S)
                return True
            except can.CanError as exc:
                if self.safety.state == SafetyState.armed:
                    self.safety.trip(Fault(FaultKind.bus_error, f"sending frame "
                                           f"{msg.arbitration_id:#x} failed: {exc}"))
                else:
                    log.warning("sending frame %#x failed: %s", msg.arbitration_id, exc)
                return False

    def _lift_safe_state(self) -> bool:
        """A trial starts: live frames may go again, if the envelope is armed."""
        with self._wire_lock:
            if self.safety.state != SafetyState.armed:
                return False
            self._safe_latched = False
            return True

    # -- the transport hooks ------------------------------------------------------------
    def _run_trial(self, command: TrialCommand, on_block: BlockCallback | None) -> TrialResult:
        ctx = self.context
        n = max(round(command.duration_s * ctx.rate_hz), 0)
        k = command.stiffness if command.assisted else np.zeros((2, 2))
        controller = HostController(ctx.reference_path, ctx.controller, ctx.rate_hz, k)
        run = TrialRun(n, controller, ctx.trained_index, ctx.rate_hz,
                       self.layout.counter_modulus)
        run.enabled_seen = not self.layout.state_has("enabled")  # status bits count
        if n == 0:
            run.finish(True)
        if self.firmware is not None:
            self.firmware.prepare_trial(command.seed, command.duration_s, k)
        block_n = max(round(self.options.block_s * ctx.rate_hz), 1)
        watchdog = self.watchdog
        assert watchdog is not None
        watchdog.expect_joint_states(n > 0)
        if n > 0:
            run.not_before = time.time()  # the bus's clock (its frames' timestamps)
            self._catch_up()
            self._lift_safe_state()
            self.loop.begin(run)
        try:
            self._stream(run, block_n, on_block)
        finally:
            watchdog.expect_joint_states(False)
            self.loop.end()
            self._end_trial()
        c = run.count
        samples = SampleBlock(run.time[:c], run.angle[:c], run.reference[:c], run.error[:c],
                              run.torque[:c], run.phase[:c])
        diagnostics = {**run.diagnostics(), "pacing": "lockstep" if self.lockstep else
                       "realtime", "ramp": round(self.safety.ramp, 3)}
        return TrialResult(samples, k.copy(), damping(k, ctx.controller.critical_damping),
                           completed=run.completed, diagnostics=diagnostics)

    def _stream(self, run: TrialRun, block_n: int, on_block: BlockCallback | None) -> None:
        """Hand blocks of samples to ``on_block`` until the trial ends."""
        while True:
            ended = run.wait(block_n, timeout=0.05)
            block = run.take() if ended or run.count - run.taken >= block_n else None
            if block is not None and on_block is not None:
                try:
                    on_block(block)
                except TrialAborted:
                    run.finish(False)
                    return
            if ended:
                return
            if self.safety.state != SafetyState.armed:
                run.finish(False)

    def _catch_up(self) -> None:
        """Real time: before a trial, the loop handles every frame already received.

        The device streams its joint states between trials too. Frames it sent while the
        loop was not reading (its process still starting, a busy machine) wait in the
        receive queue; taken for the trial's, they would make its first samples (up to
        half a second) old — the controller commanding torque from where the legs were,
        the trial ending early in wall time, the device's command timeout tripping on
        commands for ticks it has long passed, and its samples lost where the queue
        overflowed. Lock-step needs none of this: the device ticks only when asked, and
        the last trial's answer was read at its end."""
        if self.lockstep or not self.loop.thread.is_alive():
            return
        if not self.loop.drain(SETTLE_GUARD_S):
            log.warning("the CAN host loop did not read the frames waiting before the trial "
                        "within %g s", SETTLE_GUARD_S)

    def _end_trial(self) -> None:
        """Zero torque and disable after a trial; the simulated firmware settles."""
        self._safe_state()
        if self.firmware is not None:
            settle(self.firmware, self._safe_state)
        # lock-step: the device's answer to the last Sync is read before the next trial
        # (a fault ends the trial anyway; a stuck loop is the watchdog's)
        if (self.lockstep and self.safety.state == SafetyState.armed
                and self.loop.thread.is_alive() and not self.loop.drain(SETTLE_GUARD_S)):
            log.warning("the CAN host loop did not read the frames of the trial's end within "
                        "%g s", SETTLE_GUARD_S)

    def _safe_state(self) -> None:
        """Zero torque (Enable=0) on every joint, then disable; from any thread.

        The latch is set first, so no live frame follows (each is checked under the wire
        lock); a frame already inside the interface's send gets ``SAFE_STATE_WAIT_S`` to
        leave first. The torque frames carry the last joint-state counter heard.
        """
        self._safe_latched = True
        acquired = self._wire_lock.acquire(timeout=SAFE_STATE_WAIT_S)
        try:
            self._safe_latched = True  # again: a trial's start may have lifted it meanwhile
            if not acquired:
                log.error("safe state: a send has been stuck in the interface for %g s; "
                          "sending the safe state regardless", SAFE_STATE_WAIT_S)
            if self.safety.state == SafetyState.faulted:
                with contextlib.suppress(can.CanError, NotImplementedError, AttributeError):
                    self.bus.flush_tx_buffer()  # pending commands are discarded
            for msg in self.layout.safe_state_frames(self.loop.device_counter):
                try:
                    self.bus.send(msg, timeout=SEND_TIMEOUT_S)
                except can.CanError as exc:
                    log.error("safe state: sending %#x failed: %s", msg.arbitration_id, exc)
        finally:
            if acquired:
                self._wire_lock.release()

    def _fault_latched(self, fault: Fault) -> None:
        run = self.loop.run
        if run is not None:
            run.finish(False)
        if fault.kind == FaultKind.emergency_stop and fault.source != "device":
            stop = self.layout.frame("emergency_stop",
                                     source=0.0 if fault.source == "operator" else 2.0)
            if stop is not None:  # a profile without the message has no stop to hear of
                self._estop_sent_at = time.perf_counter()
                self.send_frame(stop)

    def _arm(self) -> None:
        """Clear the device's fault and wait until its heartbeat no longer reports one.

        A heartbeat received after the clear may have left the device before the device
        read the emergency stop this host sent it (a heartbeat in flight): taken as the
        clear's answer, the re-arm would end and the device's own fault, still on its way,
        would stop the next trial. So, after an emergency stop of ours, the device is first
        heard reporting it (its fault frame, or a heartbeat no longer ``disabled``); every
        ``disabled`` heard after that answers the clear."""
        self.loop.error_times.clear()
        wait_s = max(self.options.connect_timeout_s, 3 * self.options.heartbeat_period_s)
        hb = self.layout.codecs["device_heartbeat"]
        since, self._estop_sent_at = self._estop_sent_at, None
        if since is not None and hb is not None:
            self._device_reports_the_stop(since, time.perf_counter() + wait_s)
        sent = time.perf_counter()
        self.send_control(enable=False, clear_fault=True)
        self.send_start()  # a packed layout's start-up frames again (none for the generic)
        if hb is None:
            time.sleep(self.options.heartbeat_period_s)
            return
        deadline = sent + wait_s
        while time.perf_counter() < deadline:
            if self.loop.device_state_at > sent and self.loop.device_state in (
                    "disabled", "enabled"):
                return
            time.sleep(0.005)
        if self.loop.device_state_at <= sent:
            raise DeviceFault(f"the device did not answer the re-arm: no {hb.message.name} "
                              f"({hb.frame_ids[0]:#x}) within {wait_s:g} s — check power and "
                              "cabling")
        raise DeviceFault(f"the device still reports {self.loop.device_state!r} after the "
                          "re-arm (is its emergency-stop button released?)")

    def _device_reports_the_stop(self, since: float, deadline: float) -> None:
        """Wait (until ``deadline``) to hear the device report the emergency stop sent at
        ``since``: a fault frame, or a heartbeat of a faulted or stopped device."""
        loop = self.loop
        while time.perf_counter() < deadline:
            if loop.device_fault_at > since or (loop.device_state_at > since and
                                                loop.device_state in ("estopped", "faulted")):
                return
            time.sleep(0.005)
        log.warning("re-arm: the device did not report the emergency stop sent to it; "
                    "clearing its fault all the same")

    def _start_day(self, day: int, state: dict[str, Any] | None) -> None:
        if self.firmware is not None:
            check_firmware_state(self.name, state)
            self.firmware.start_day(day, (state or {}).get("firmware"))

    def _state(self) -> dict[str, Any]:
        if self.firmware is None:
            return {}
        return {"firmware": self.firmware.model_state.to_dict(),
                "firmware_model": FIRMWARE_MODEL_VERSION}

    def _rest(self, duration_s: float) -> None:
        if self.firmware is not None:
            self.firmware.rest(duration_s)

    def _close(self) -> None:
        self._shutdown()

    def _shutdown(self) -> None:
        # the watchdog first: a loop thread stopped under its eyes is no loop_crashed fault
        if self.watchdog is not None:
            self.watchdog.stop()
        self.loop.stop()
        if self.firmware is not None:
            self.firmware.stop()
        for bus in (self.bus, self._firmware_bus):
            if bus is not None:
                try:
                    bus.shutdown()
                except can.CanError as exc:
                    log.warning("closing the bus: %s", exc)
