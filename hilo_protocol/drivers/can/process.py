"""The processes of an isolated CAN loop: the host loop's own, and the simulated device's.

:func:`loop_main` runs in the host loop's process (docs/can.md §10). It asks for real-time
scheduling, locked memory and the profile's CPUs first, builds a
:class:`~hilo_protocol.drivers.can.driver.CanExoskeleton` — with its safety envelope,
watchdog, emergency stop and re-arm ramp, all in this process — and serves the engine's
side (:class:`~hilo_protocol.drivers.can.isolated.IsolatedCan`) over a pipe. Samples go
back over the bounded :class:`~hilo_protocol.drivers.can.ring.SampleRing`, faults and
results over the pipe through an outbox thread, so no thread of the loop ever waits for
the engine. The pipe's end-of-file is the engine's death: the loop commands the safe state
and exits.

:func:`device_main` runs the simulated firmware as a node of its own, as hardware would
be: on the other end of a :class:`~hilo_protocol.drivers.can.socket_bus.SocketBus`, with
the simulator's side channel (walk seeds, rest, the participant's state) on a pipe. It
outlives the engine until the host loop is gone too, so a host that dies is met by the
firmware's own timeouts.
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import sys
import threading
import time
from dataclasses import replace
from typing import Any

from hilo_protocol.drivers.base import DeviceContext, SampleBlock, TrialAborted
from hilo_protocol.drivers.can.options import CanOptions
from hilo_protocol.drivers.can.realtime import (
    RealtimeReport,
    apply_realtime,
    collect_between_trials,
    name_process,
    quiet_gc,
)
from hilo_protocol.drivers.safety import Fault, FaultKind

log = logging.getLogger(__name__)

#: The processes' names (``ps``, ``top``, ``/proc/<pid>/comm``).
LOOP_PROCESS_NAME, DEVICE_PROCESS_NAME = "hilo-can-loop", "hilo-can-device"
#: The GIL's switch interval in the loop's process (Python's default 5 ms): a frame that
#: wakes the loop while another of its threads runs Python waits at most this long.
GIL_SWITCH_S = 0.0005
#: The loop process's blocks of samples towards the ring (seconds, at least a period).
RING_BLOCK_S = 0.05
#: How long the orphaned device waits for the host to go before it stops itself.
ORPHAN_GRACE_S = 10.0


def fault_from_dict(d: dict[str, Any]) -> Fault:
    """A :class:`Fault` back from :meth:`Fault.to_dict`."""
    return Fault(FaultKind(d["kind"]), d["message"], d.get("source", "host"))


def _follow_the_engine() -> None:
    """Ctrl-C and SIGTERM reach the whole process group: the engine stops the session
    safely and closes us; we never stop on our own (the pipe's end is the engine's death)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _logging(name: str) -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"hilo {name}[%(process)d] %(levelname)s: %(message)s")
    logging.getLogger("hilo_protocol.drivers.safety").setLevel(logging.WARNING)


def _rt(options: CanOptions) -> RealtimeReport:
    return apply_realtime(options.rt_priority, options.cpu_affinity, options.lock_memory)


# -- the host loop's process ---------------------------------------------------------------
def loop_context(context: DeviceContext, options: CanOptions) -> DeviceContext:
    """The context the loop's process builds its driver with: the device on the socket
    bus (no simulated firmware of its own), blocks small enough for a smooth stream."""
    opts = dict(context.options)
    firmware = dict(opts.get("simulated_firmware") or {})
    firmware["enabled"] = False
    opts["simulated_firmware"] = firmware
    opts["block_s"] = max(RING_BLOCK_S, 1.0 / context.rate_hz)
    opts["isolation"] = "thread"
    return replace(context, options=opts)


class LoopServer:
    """The loop's process serving the engine (see the module docstring)."""

    def __init__(self, conn: Any, driver: Any, ring: Any) -> None:
        self.conn = conn
        self.driver = driver
        self.ring = ring
        self.outbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.work: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.aborted = False
        driver.add_fault_listener(lambda f: self.outbox.put(("fault", f.to_dict())))
        threading.Thread(target=self._send_outbox, name="hilo-loop-outbox",
                         daemon=True).start()
        threading.Thread(target=self._work, name="hilo-loop-work", daemon=True).start()

    def _send_outbox(self) -> None:
        while True:
            item = self.outbox.get()
            try:
                self.conn.send(item)
            except (OSError, EOFError):
                return

    def _on_block(self, block: SampleBlock) -> None:
        self.ring.put(block)  # never waits: beyond the bound, dropped and counted
        if self.aborted:
            raise TrialAborted("the engine ended the trial")

    def _work(self) -> None:
        while True:
            kind, *args = self.work.get()
            try:
                if kind == "run_trial":
                    self.aborted = False
                    result = self.driver.run_trial(args[0], self._on_block)
                    collect_between_trials()
                    self.outbox.put(("result", result))
                elif kind == "arm":
                    self.driver.arm()
                    self.outbox.put(("arm", None))
            except Exception as exc:
                log.exception("the loop's process failed in %s", kind)
                self.outbox.put((kind, f"{type(exc).__name__}: {exc}"))

    def serve(self) -> None:
        """Read the engine's requests until it closes us or is gone."""
        while True:
            try:
                kind, *args = self.conn.recv()
            except (EOFError, OSError):
                log.error("the engine process is gone: commanding the safe state and "
                          "stopping the host loop")
                self.driver.close()
                return
            if kind == "safe_state":
                self.driver.safe_state()
            elif kind == "trip":
                self.driver.safety.trip(fault_from_dict(args[0]))
            elif kind == "abort":
                self.aborted = True
                run = self.driver.loop.run
                if run is not None:
                    run.finish(False)
            elif kind == "close":
                self.driver.close()
                self.conn.send(("closed",))
                return
            else:
                self.work.put((kind, *args))


def loop_main(conn: Any, sock: Any, ring_path: str, ring_capacity: int,
              context: DeviceContext, options: CanOptions) -> None:
    """The host loop's process (a ``spawn`` target)."""
    report = _rt(options)  # first: every thread started from here on inherits it
    sys.setswitchinterval(GIL_SWITCH_S)
    name_process(LOOP_PROCESS_NAME)
    _follow_the_engine()
    _logging("loop")
    from hilo_protocol.drivers.can.driver import CanExoskeleton
    from hilo_protocol.drivers.can.ring import SampleRing
    from hilo_protocol.drivers.can.socket_bus import SocketBus
    try:
        ring = SampleRing.attach(ring_path, ring_capacity)
        bus = SocketBus(sock) if sock is not None else None
        driver = CanExoskeleton(loop_context(context, options), bus=bus)
    except Exception as exc:
        conn.send(("error", type(exc).__name__, str(exc)))
        return
    server = LoopServer(conn, driver, ring)
    quiet_gc()
    conn.send(("ready", report.to_dict()))
    server.serve()
    os._exit(0)  # the daemon threads (loop, watchdog) end with the process


# -- the simulated device's process ----------------------------------------------------------
def device_main(conn: Any, sock: Any, context: DeviceContext, options: CanOptions) -> None:
    """The simulated firmware as a node of its own (a ``spawn`` target)."""
    # real-time firmware, as on the device, whatever the host loop's own scheduling
    report = apply_realtime(options.simulated_firmware.rt_priority, None, lock=True)
    name_process(DEVICE_PROCESS_NAME)
    _follow_the_engine()
    _logging("firmware")
    from hilo_protocol.drivers.can.layout import Layout
    from hilo_protocol.drivers.can.personality import firmware_class
    from hilo_protocol.drivers.can.socket_bus import SocketBus
    try:
        bus = SocketBus(sock, drop_when_full=True)
        firmware = firmware_class(options.simulated_firmware.personality)(
            Layout(options, context.limits), bus, participant_seed=context.participant_seed,
            path=context.reference_path, trained_index=context.trained_index,
            rate_hz=context.rate_hz, max_torque=context.limits.max_torque,
            lockstep=options.lockstep(context.realtime), options=options.simulated_firmware,
            heartbeat_period_s=options.heartbeat_period_s,
            participant_model=context.participant_model)
        firmware.start()
    except Exception as exc:
        conn.send(("error", type(exc).__name__, str(exc)))
        return
    quiet_gc()
    conn.send(("ready", report.to_dict()))
    orphaned = True
    while True:
        try:
            kind, *args = conn.recv()
        except (EOFError, OSError):
            break
        if kind == "stop":
            orphaned = False
            break
        try:
            conn.send(("ok", _device_call(firmware, kind, args)))
        except Exception as exc:
            conn.send(("error", type(exc).__name__, str(exc)))
    if orphaned and not bus.drained:  # the engine is gone; the host may not be
        log.info("the engine process is gone; the device runs on until the host is gone")
        end = time.monotonic() + ORPHAN_GRACE_S
        # until the host's end is closed and every frame it sent before (its safe state)
        # has been read: a send that found it closed does not end the wait
        while not bus.drained and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.2)  # the host's last frames are handled
    firmware.stop()
    os._exit(0)


def _device_call(firmware: Any, kind: str, args: list[Any]) -> Any:
    if kind == "prepare_trial":
        firmware.prepare_trial(*args)
    elif kind == "wait_idle":
        return firmware.wait_idle(*args)
    elif kind == "start_day":
        firmware.start_day(*args)
    elif kind == "rest":
        firmware.rest(*args)
    elif kind == "model_state":
        return firmware.model_state.to_dict()
    elif kind == "press_estop":
        firmware.press_estop()
    elif kind == "release_estop":
        firmware.release_estop()
    elif kind == "status":
        return {"fault_code": firmware.fault_code, "enabled": firmware.enabled,
                "command": firmware.command.tolist(), "stats": dict(firmware.stats),
                "tick_count": firmware.tick_count, "latched_tick": firmware.latched_tick,
                "timeout_ticks": firmware.timeout_ticks,
                "last_command_tick": firmware.last_command_tick.tolist()}
    else:
        raise ValueError(f"unknown request {kind!r}")
    return None
