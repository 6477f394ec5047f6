"""The engine's side of a CAN loop in a process of its own (``isolation``, docs/can.md §10).

:class:`IsolatedCan` is the driver the engine sees. The host loop — and with it the
safety envelope, the watchdog, the emergency stop and the re-arm ramp — runs in a
``spawn``-ed process (:func:`~hilo_protocol.drivers.can.process.loop_main`) with
real-time scheduling, locked memory and no collector pauses; the engine's threads
(console, feedback page, recorder, journal) cannot hold it up, not even through the GIL.

* Requests (a trial, the safe state, a re-arm, the emergency stop) go over a pipe; the
  loop's process reads them on a thread of its own.
* Samples come back over a bounded shared-memory ring that never blocks the loop;
  beyond its bound they are dropped and counted (``dropped_samples`` in the trial's
  diagnostics, journaled). The trial's result, with every sample, comes over the pipe.
* Faults latched in the loop's process are mirrored into this envelope (so the engine
  sees them at once); faults latched here (the operator's emergency stop, a bad block)
  are forwarded there.
* The loop's process ending (a kill -9, a crash) is a ``loop_crashed`` fault here; the
  device, no longer commanded, goes to its safe state by its own timeouts. The engine's
  process ending is the end of the pipe for the loop's process: it commands the safe
  state and exits.

With ``simulated_firmware.enabled`` the simulated device is a process of its own too
(:func:`~hilo_protocol.drivers.can.process.device_main`), on the other end of a
:class:`~hilo_protocol.drivers.can.socket_bus.SocketBus` — as hardware would be.
"""

from __future__ import annotations

import logging
import multiprocessing
import queue
import threading
import time
from typing import Any

import numpy as np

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
from hilo_protocol.drivers.can.firmware import settle
from hilo_protocol.drivers.can.options import CanOptions, parse_options
from hilo_protocol.drivers.can.process import device_main, fault_from_dict, loop_main
from hilo_protocol.drivers.can.ring import SampleRing
from hilo_protocol.drivers.can.socket_bus import socket_pair
from hilo_protocol.drivers.safety import Fault, FaultKind
from hilo_protocol.errors import DeviceFault, UserError
from hilo_protocol.storage.events import RealtimeRefused

log = logging.getLogger(__name__)

#: Longest a process of the loop may take to start (imports, the compiled participant).
START_TIMEOUT_S = 120.0
#: How often the engine's side looks at the ring during a trial.
POLL_S = 0.02
#: Real time: no sample from the loop's process for this many ``loop_timeout_s`` (at
#: least ``STALL_MIN_S``) during a trial is a ``loop_stalled`` fault on the engine's side
#: (the loop's own watchdog cannot report a process that was stopped).
STALL_LOOPS, STALL_MIN_S = 20, 2.0
#: Longest the engine's side waits for the loop's process to end a trial it aborted.
ABORT_WAIT_S = 5.0


def _spawn() -> Any:
    return multiprocessing.get_context("spawn")


def _wait_ready(conn: Any, process: Any, what: str) -> dict[str, Any]:
    deadline = time.monotonic() + START_TIMEOUT_S
    while not conn.poll(0.1):
        if not process.is_alive():
            raise DeviceFault(f"the {what} process ended while starting "
                              f"(exit code {process.exitcode})")
        if time.monotonic() > deadline:
            process.kill()
            raise DeviceFault(f"the {what} process did not start within {START_TIMEOUT_S:g} s")
    reply = conn.recv()
    if reply[0] == "error":
        process.join(5.0)
        error = UserError if reply[1] == "UserError" else DeviceFault
        raise error(reply[2])
    return reply[1]


class FirmwareClient:
    """The simulated device's process, seen from the engine's (its side channel)."""

    def __init__(self, sock: Any, context: DeviceContext, options: CanOptions) -> None:
        ctx = _spawn()
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=device_main, args=(child, sock, context, options),
                                   name="hilo-can-firmware", daemon=True)
        self.process.start()
        child.close()
        self._lock = threading.Lock()
        self.report = _wait_ready(self.conn, self.process, "simulated device")

    @property
    def pid(self) -> int:
        """The device process's id."""
        return int(self.process.pid or 0)

    def call(self, kind: str, *args: Any) -> Any:
        """One request, answered."""
        with self._lock:
            self.conn.send((kind, *args))
            reply = self.conn.recv()
        if reply[0] == "error":
            raise DeviceFault(f"simulated device: {reply[1]}: {reply[2]}")
        return reply[1]

    def prepare_trial(self, seed: int, duration_s: float, stiffness: np.ndarray) -> None:
        """As :meth:`SimulatedFirmware.prepare_trial`."""
        self.call("prepare_trial", seed, duration_s, stiffness)

    def wait_idle(self, timeout: float = 1.0) -> bool:
        """As :meth:`SimulatedFirmware.wait_idle`."""
        return bool(self.call("wait_idle", timeout))

    def is_alive(self) -> bool:
        """Whether the device's process still runs."""
        return self.process.is_alive()

    def stop(self) -> None:
        """Stop the device's process."""
        try:
            with self._lock:
                self.conn.send(("stop",))
        except (OSError, EOFError):
            pass
        self.process.join(5.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(5.0)
        self.conn.close()


class IsolatedCan(DeviceDriver):
    """``driver: can`` with the host loop in a process of its own (module docstring)."""

    name = "can"
    #: The loop process's entry point (a test swaps it to simulate a refusal).
    loop_target = staticmethod(loop_main)

    @classmethod
    def check_profile(cls, options: dict[str, Any], limits: DeviceLimits, realtime: bool,
                      rate_hz: float = 100.0) -> None:
        """As :meth:`CanExoskeleton.check_profile`."""
        from hilo_protocol.drivers.can.driver import CanExoskeleton
        CanExoskeleton.check_profile(options, limits, realtime, rate_hz)

    def __init__(self, context: DeviceContext) -> None:
        super().__init__(context)
        self.check_profile(context.options, context.limits, context.realtime, context.rate_hz)
        self.options: CanOptions = parse_options(context.options, context.rate_hz)
        self.firmware: FirmwareClient | None = None
        self.ring = SampleRing.create(self.options.sample_buffer)
        self._send_lock = threading.Lock()
        self._replies: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._mirroring = threading.local()
        self._closing = False
        self._dead: str | None = None
        self._notices: list[RealtimeRefused] = []
        host_sock = device_sock = None
        try:
            if self.options.simulated_firmware.enabled:
                host_sock, device_sock = socket_pair()
                self.firmware = FirmwareClient(device_sock, context, self.options)
                device_sock.close()
            ctx = _spawn()
            self._conn, child = ctx.Pipe()
            self.process = ctx.Process(
                target=self.loop_target, name="hilo-can-loop", daemon=True,
                args=(child, host_sock, self.ring.path, self.ring.capacity, context,
                      self.options))
            self.process.start()
            child.close()
            if host_sock is not None:
                host_sock.close()
            self.report: dict[str, Any] = _wait_ready(self._conn, self.process, "host loop")
        except BaseException:
            self._shutdown()
            raise
        self._reader = threading.Thread(target=self._read, name="hilo-can-loop-reader",
                                        daemon=True)
        self._reader.start()
        self._tell_realtime()

    # -- what the engine's side knows ---------------------------------------------------
    @property
    def loop_pid(self) -> int:
        """The host loop's process id."""
        return int(self.process.pid or 0)

    def _tell_realtime(self) -> None:
        """Say once (log and journal) that real-time scheduling was refused."""
        r = self.report
        if r.get("refused"):
            log.warning("the CAN host loop runs WITHOUT real-time scheduling (%s): it keeps "
                        "its deadlines only while the machine is not busy — run as root or "
                        "grant CAP_SYS_NICE / an rtprio limit (docs/can.md §10)", r["refused"])
            self._notices.append(RealtimeRefused(
                reason=r["refused"], asked=f"SCHED_FIFO {self.options.rt_priority}",
                memory_locked=r.get("memory_locked"), pid=r.get("pid")))
        elif r.get("memory_refused"):
            log.warning("the CAN host loop's memory is not locked (%s)", r["memory_refused"])

    def take_notices(self) -> list[RealtimeRefused]:
        """Events for the journal the driver has to tell once (then forgotten)."""
        notices, self._notices = self._notices, []
        return notices

    # -- the pipe ---------------------------------------------------------------------
    def _post(self, *message: Any) -> bool:
        if self._dead is not None:
            return False
        try:
            with self._send_lock:
                self._conn.send(message)
            return True
        except (OSError, EOFError, ValueError):
            return False

    def _read(self) -> None:
        while True:
            try:
                message = self._conn.recv()
            except (EOFError, OSError):
                break
            if message[0] == "fault":
                self._mirror(fault_from_dict(message[1]))
            else:
                self._replies.put(message)
        self.process.join(1.0)
        self._dead = f"exit code {self.process.exitcode}"
        if not self._closing:
            log.error("the CAN host loop's process (pid %d) ended (%s)", self.loop_pid,
                      self._dead)
            self.safety.trip(Fault(FaultKind.loop_crashed, f"the host loop's process (pid "
                                   f"{self.loop_pid}) ended ({self._dead}); the device goes "
                                   "to its safe state by its own timeouts"))
        self._replies.put(("dead", self._dead))

    def _mirror(self, fault: Fault) -> None:
        """Latch a fault the loop's envelope latched (not forwarded back)."""
        self._mirroring.on = True
        try:
            self.safety.trip(fault)
        finally:
            self._mirroring.on = False

    def _reply(self, kind: str, timeout: float | None) -> Any:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            try:
                message = self._replies.get(timeout=left)
            except queue.Empty:
                raise DeviceFault(f"the host loop's process did not answer {kind}") from None
            if message[0] == kind:
                return message[1]
            if message[0] == "dead":
                self._replies.put(message)
                raise DeviceFault(f"the host loop's process ended ({message[1]})")

    # -- the transport hooks ------------------------------------------------------------
    def _run_trial(self, command: TrialCommand, on_block: BlockCallback | None) -> TrialResult:
        ctx = self.context
        if self._dead is not None:
            raise DeviceFault(f"the host loop's process ended ({self._dead})")
        k = command.stiffness if command.assisted else np.zeros((2, 2))
        if self.firmware is not None:
            self.firmware.prepare_trial(command.seed, command.duration_s, k)
        dropped_before = self.ring.dropped
        block_n = max(round(self.options.block_s * ctx.rate_hz), 1)
        self._post("run_trial", command)
        # real time: a loop process that stopped (not ended) is a stall, in wall time
        stall_s = 0.0 if self.options.lockstep(ctx.realtime) else max(
            STALL_LOOPS * ctx.limits.loop_timeout_s, STALL_MIN_S)
        heard = time.monotonic()
        pending: list[SampleBlock] = []
        result: Any = None
        try:
            while result is None:
                try:
                    message = self._replies.get(timeout=POLL_S)
                except queue.Empty:
                    message = None
                if message is not None and message[0] == "dead":
                    self._replies.put(message)
                    result = message
                elif message is not None and message[0] == "result":
                    result = message[1]
                elif message is not None and message[0] == "run_trial":
                    raise DeviceFault(f"the host loop's process failed: {message[1]}")
                block = self.ring.take()
                if block is not None:
                    pending.append(block)
                    heard = time.monotonic()
                elif result is None and stall_s and time.monotonic() - heard > stall_s:
                    self.safety.trip(Fault(FaultKind.loop_stalled, "the host loop's process "
                                           f"(pid {self.loop_pid}) sent no sample for "
                                           f"{time.monotonic() - heard:.1f} s", "watchdog"))
                    raise TrialAborted(str(self.safety.fault))
                if pending and (result is not None
                                or sum(len(b) for b in pending) >= block_n):
                    block, pending = SampleBlock.concatenate(pending), []
                    if on_block is not None:
                        on_block(block)
        except BaseException:
            if result is None:  # the loop's process still runs the trial: end it there
                self._abort()
            raise
        finally:
            dropped = self.ring.dropped - dropped_before
            if dropped:
                log.warning("%d samples of trial %s dropped on their way to the engine "
                            "(it fell behind the loop)", dropped, command.step_id)
        if isinstance(result, tuple):  # the loop's process died during the trial
            raise TrialAborted(f"the host loop's process ended ({result[1]})")
        if self.firmware is not None:
            settle(self.firmware)  # (the loop's process sent the disable)
        loop_counters = {key: result.diagnostics.get(key, 0)
                         for key in self.safety.counters.to_dict()}
        for key, value in loop_counters.items():  # the loop's envelope counted these
            setattr(self.safety.counters, key, getattr(self.safety.counters, key) + value)
        result.diagnostics = {**result.diagnostics, "isolation": "process",
                              "scheduling": self.report.get("scheduling"),
                              "dropped_samples": dropped}
        fault = result.diagnostics.get("fault")
        if fault and self.safety.fault is None:  # its message may still be on the way
            self._mirror(fault_from_dict(fault))
        return result

    def _abort(self) -> None:
        """The engine's side left a trial: end it in the loop's process and wait for it."""
        if not self._post("abort"):
            return
        try:
            self._reply("result", ABORT_WAIT_S)
        except DeviceFault as exc:
            log.error("aborting the trial: %s", exc)

    def _safe_state(self) -> None:
        self._post("safe_state")

    def _fault_latched(self, fault: Fault) -> None:
        if not getattr(self._mirroring, "on", False):
            self._post("trip", fault.to_dict())  # the loop's envelope latches it too

    def _arm(self) -> None:
        if self._dead is not None:
            raise DeviceFault(f"the host loop's process ended ({self._dead}): start the "
                              "session again to resume")
        self._post("arm")
        error = self._reply("arm", START_TIMEOUT_S)
        if error is not None:
            raise DeviceFault(error)

    def _start_day(self, day: int, state: dict[str, Any] | None) -> None:
        if self.firmware is not None:
            from hilo_protocol.drivers.can.driver import check_firmware_state
            check_firmware_state(self.name, state)
            self.firmware.call("start_day", day, (state or {}).get("firmware"))

    def _state(self) -> dict[str, Any]:
        if self.firmware is None:
            return {}
        from hilo_protocol.drivers.can.driver import FIRMWARE_MODEL_VERSION
        return {"firmware": self.firmware.call("model_state"),
                "firmware_model": FIRMWARE_MODEL_VERSION}

    def _rest(self, duration_s: float) -> None:
        if self.firmware is not None:
            self.firmware.call("rest", duration_s)

    def _close(self) -> None:
        self._shutdown()

    def _shutdown(self) -> None:
        self._closing = True
        process = getattr(self, "process", None)
        if process is not None:
            if self._post("close"):
                process.join(5.0)
            if process.is_alive():
                process.kill()
            process.join(5.0)
            reader = getattr(self, "_reader", None)
            if reader is not None and reader is not threading.current_thread():
                # the loop's end of the pipe is gone: the reader meets its EOF and ends;
                # closing the pipe under a reader mid-recv broke it (TypeError, CI)
                reader.join(5.0)
            self._conn.close()
        if self.firmware is not None:
            self.firmware.stop()
        self.ring.close()
