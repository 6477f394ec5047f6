"""The host control loop: joint states in, torque commands out, on the driver's bus thread.

One thread (:class:`HostLoop`) owns the receiving side of the bus for the driver's whole
life: between trials it watches for faults, emergency stops and the device's heartbeat;
during a trial (:class:`TrialRun`) it assembles each sample's joint-state frames into a
tick, runs the path controller and sends one torque command per joint. It is not
``can.Notifier``, which stops silently when a listener raises: any exception here latches
a ``loop_crashed`` fault, and the watchdog of the base driver catches a stall or a
thread that ended.

Accounting per trial (journaled): ``ticks`` processed, ``lost_ticks`` (counter gaps,
within the trial), ``incomplete_ticks`` (a joint's frame missing at the deadline, its last
value used), ``late_frames`` (arrived after their tick was processed), ``duplicate_frames``,
``missed_deadlines`` (commands sent later than one period after the tick's first frame),
``period_ms`` and ``jitter_ms`` (tick intervals and their distance from the period),
``resyncs`` (lock-step: a period asked for again when the device did not answer in full),
``skipped_ticks`` (no command: a joint not heard from yet), ``error_frames``,
and the sensor-to-command latency and tick period statistics: ``latency_ms`` (a tick's
last frame received → its commands sent), and where the interface timestamps frames
(python-can's ``timestamp``, wall time of the frame on the bus) ``lateness_ms`` (a
joint-state frame on the bus → the loop has it) and ``bus_latency_ms`` (a tick's first
frame on the bus → its commands sent).

Time. In real time every timeout is in wall seconds. In lock-step the host steps a
simulated device, so its timeouts are in device time (:class:`DeviceTime`): the periods
the host has asked the device for. A busy machine slows host and device alike and trips
nothing; a device that does not answer still does, after the same number of periods as in
real time. The waits before asking again are wall time — ``lockstep_wait_s``, doubled
each time in a row the device did not answer (up to :data:`LOCKSTEP_WAIT_MAX_S`), so a
device starved of CPU for a while is not mistaken for a silent one — and they only ever
ask again: in lock-step a tick is not closed while one of its joints' frames is missing
but asked for again, so the samples never depend on the machine's speed.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from hilo_protocol.drivers.base import SampleBlock
from hilo_protocol.drivers.can.control import HostController
from hilo_protocol.drivers.can.layout import DEVICE_STATES, HOST_STATES, JointState, Layout
from hilo_protocol.drivers.safety import Fault, FaultKind, SafetyState

if TYPE_CHECKING:
    from hilo_protocol.drivers.can.driver import CanExoskeleton

log = logging.getLogger(__name__)

#: Longest the loop blocks in ``recv`` (it feeds the watchdog each iteration).
POLL_S = 0.005
#: Lock-step: the longest the host waits (wall seconds) before asking a device that has not
#: answered again (the wait doubles from ``lockstep_wait_s`` up to this).
LOCKSTEP_WAIT_MAX_S = 0.5
#: Timeouts compare with this slack, so that device time (a whole number of periods)
#: reaches a timeout of a whole number of periods exactly, not by rounding.
TIME_EPS = 1e-9


class DeviceTime:
    """Lock-step's clock: seconds of device time, one period per period the host asked for
    (a Sync, or a request repeated because the device did not answer)."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.steps = 0

    def step(self) -> None:
        """The host asked the device for one more period."""
        self.steps += 1

    def __call__(self) -> float:
        return self.steps * self.period


@dataclass
class Tick:
    """The frames of one sample (one counter value) received so far."""

    counter: int
    index: int  # sample index in the trial
    first: float  # perf_counter() of the first frame
    last: float
    states: dict[int, JointState] = field(default_factory=dict)
    on_bus: float = 0.0  # the first frame's bus timestamp (time.time(); 0: none)


class TrialRun:
    """One trial as the host loop runs it; the driver's thread reads its samples."""

    def __init__(self, n: int, controller: HostController, trained: int, rate_hz: float,
                 modulus: int | None) -> None:
        self.n = n
        self.controller = controller
        self.trained = trained
        self.period = 1.0 / rate_hz
        self.modulus = modulus or 256
        self._synthetic = modulus is None  # no counter signal: group frames by arrival
        self.time = np.zeros(n)
        self.angle = np.zeros((n, 2, 2))
        self.reference = np.zeros((n, 2, 2))
        self.error = np.zeros((n, 2, 2))
        self.torque = np.zeros((n, 2, 2))
        self.phase = np.full(n, np.nan)
        self.count = 0
        self.taken = 0
        self.open: Tick | None = None
        self.last_counter: int | None = None
        self.last_index = -1
        self.last_joints: set[int] = set()
        self.enabled_seen = False
        self.started = time.perf_counter()
        self.finished = threading.Event()
        self.completed = False
        self._cond = threading.Condition()
        self.counts = dict.fromkeys(("ticks", "lost_ticks", "incomplete_ticks", "late_frames",
                                     "duplicate_frames", "missed_deadlines", "resyncs",
                                     "error_frames", "skipped_ticks", "stale_frames"), 0)
        #: Joint states stamped (on the bus, ``time.time()``) before this are stale: sent
        #: before the trial was asked for, they were waiting in the receive queue.
        self.not_before = 0.0
        self.latency: list[float] = []
        self.lateness: list[float] = []
        self.bus_latency: list[float] = []
        self.frame_stamp = 0.0  # the bus timestamp of the frame being accepted
        self.periods: list[float] = []
        self._previous_first: float | None = None
        self._previous_index = -1

    # -- assembling ticks from frames -----------------------------------------------------
    def accept(self, state: JointState, now: float) -> Tick | None:
        """Add one frame; returns a tick to process now (complete, or superseded)."""
        c = self._counter(state)
        if self.open is not None:
            if c == self.open.counter:
                if state.joint in self.open.states:
                    self.counts["duplicate_frames"] += 1
                    return None
                self.open.states[state.joint] = state
                self.open.last = now
                return self.close() if len(self.open.states) == 4 else None
            delta = (c - self.open.counter) % self.modulus
            if delta >= self.modulus // 2:
                self.counts["late_frames"] += 1
                return None
            superseded = self.close()
            self._open(c, state, now, self.last_index + delta)
            return superseded
        index = 0
        if self.last_counter is not None:
            delta = (c - self.last_counter) % self.modulus
            if delta == 0 or delta >= self.modulus // 2:
                key = "duplicate_frames" if delta == 0 and state.joint in self.last_joints \
                    else "late_frames"
                self.counts[key] += 1
                return None
            index = self.last_index + delta
        self._open(c, state, now, index)
        return None

    def _counter(self, state: JointState) -> int:
        if not self._synthetic and state.counter is not None:
            return state.counter
        # no counter: a joint seen again starts the next sample
        base = self.open.counter if self.open is not None else (
            -1 if self.last_counter is None else self.last_counter)
        if self.open is not None and state.joint not in self.open.states:
            return base
        return (base + 1) % self.modulus

    def _open(self, counter: int, state: JointState, now: float, index: int) -> None:
        if self.last_counter is not None:  # lost: the trial's ticks skipped over (a gap
            # that runs past the trial's end counts up to its end only)
            self.counts["lost_ticks"] += max(min(index, self.n) - self.last_index - 1, 0)
        self.open = Tick(counter, index, now, now, {state.joint: state}, self.frame_stamp)

    def close(self) -> Tick:
        """Take the open tick for processing (complete or not)."""
        tick = self.open
        assert tick is not None
        self.open = None
        self.last_counter, self.last_index = tick.counter, tick.index
        self.last_joints = set(tick.states)
        if len(tick.states) < 4:
            self.counts["incomplete_ticks"] += 1
        return tick

    # -- samples --------------------------------------------------------------------------
    def record(self, tick: Tick, angle: np.ndarray, reference: np.ndarray, error: np.ndarray,
               torque: np.ndarray, phase: float, sent_at: float) -> None:
        """Store the processed sample of ``tick``."""
        i = self.count
        if i < self.n:
            self.time[i] = tick.index * self.period
            self.angle[i], self.reference[i], self.error[i] = angle, reference, error
            self.torque[i], self.phase[i] = torque, phase
        self.counts["ticks"] += 1
        self.latency.append(sent_at - tick.last)
        if tick.on_bus > 0:
            self.bus_latency.append(time.time() - tick.on_bus)
        if self._previous_first is not None and tick.index == self._previous_index + 1:
            self.periods.append(tick.first - self._previous_first)
        self._previous_first, self._previous_index = tick.first, tick.index
        with self._cond:
            self.count = min(i + 1, self.n)
            self._cond.notify_all()

    def finish(self, completed: bool) -> None:
        """End the trial (completed, or stopped by a fault)."""
        with self._cond:
            if not self.finished.is_set():
                self.completed = completed
                self.finished.set()
            self._cond.notify_all()

    def wait(self, block_n: int, timeout: float) -> bool:
        """Wait until ``block_n`` new samples are ready or the trial ended; True if ended."""
        with self._cond:
            self._cond.wait_for(lambda: self.finished.is_set()
                                or self.count - self.taken >= block_n, timeout)
            return self.finished.is_set()

    def take(self) -> SampleBlock | None:
        """The samples not yet taken (None if there are none)."""
        with self._cond:
            a, b = self.taken, self.count
            self.taken = b
        if b <= a:
            return None
        return SampleBlock(self.time[a:b].copy(), self.angle[a:b].copy(),
                           self.reference[a:b].copy(), self.error[a:b].copy(),
                           self.torque[a:b].copy(), self.phase[a:b].copy())

    def diagnostics(self) -> dict[str, Any]:
        """The trial's counters and timing statistics (milliseconds), JSON-friendly."""
        out: dict[str, Any] = dict(self.counts)
        jitter = np.abs(np.asarray(self.periods) - self.period)
        for name, values in (("latency_ms", self.latency), ("period_ms", self.periods),
                             ("jitter_ms", jitter), ("lateness_ms", self.lateness),
                             ("bus_latency_ms", self.bus_latency)):
            if len(values):
                ms = np.asarray(values) * 1e3
                out[name] = {"p50": round(float(np.percentile(ms, 50)), 3),
                             "p99": round(float(np.percentile(ms, 99)), 3),
                             "max": round(float(ms.max()), 3)}
        return out


class HostLoop:
    """The driver's bus thread (see the module docstring)."""

    def __init__(self, driver: CanExoskeleton, recv: Callable[[float], Any],
                 layout: Layout, lockstep: bool) -> None:
        self.driver = driver
        self.recv = recv
        self.layout = layout
        self.lockstep = lockstep
        o = driver.options
        self.period = 1.0 / driver.context.rate_hz
        self.deadline = o.lockstep_wait_s if lockstep else (o.deadline_s or self.period / 2)
        #: The time every timeout of the loop (and the watchdog) counts in: device time in
        #: lock-step, wall time (``perf_counter``) in real time.
        self.device_time = DeviceTime(self.period)
        self.clock: Callable[[], float] = self.device_time if lockstep else time.perf_counter
        sync = layout.codecs.get("sync")
        #: Lock-step: missing frames of a tick can be asked for again (Sync of the counter
        #: before, which a device answers by sending its states again).
        self.can_reask = (lockstep and layout.counter_modulus is not None
                          and sync is not None and sync.has("counter"))
        self.run: TrialRun | None = None
        self.angle = np.zeros((2, 2))
        self.velocity = np.zeros((2, 2))
        self.known = np.zeros(4, dtype=bool)
        #: The Counter of the last joint state heard (the safe state's commands carry it).
        self.device_counter: int | None = None
        self.last_frame = np.zeros(4)
        self.last_heartbeat_sent = 0.0
        self.last_heartbeat_device = 0.0  # lock-step: device time of the last one sent
        self.heartbeat_counter = 0
        #: Lock-step: ticks the device has answered. The device's heartbeat is timed on
        #: them, not on :attr:`clock`: a request asked again (a lost or slow frame) is a
        #: period of the host's device time but not one the device ticked, and its
        #: heartbeat comes every so many of its own ticks.
        self.ticks_answered = 0
        self.last_device_heartbeat = self._heartbeat_clock()
        self.device_state = "unknown"  # from the device heartbeat: disabled, enabled, ...
        self.device_state_at = 0.0
        #: When the device last sent a fault frame (``time.perf_counter()`` of its receipt).
        self.device_fault_at = 0.0
        self.device_heard = threading.Event()
        self.error_times: list[float] = []
        self.last_poke = 0.0
        #: Lock-step: requests in a row the device has not answered (each waits longer).
        self.unanswered = 0
        self._stop = threading.Event()
        #: Between trials: callers waiting for the loop to handle every frame received.
        self._drains: list[threading.Event] = []
        self._drains_lock = threading.Lock()
        self.thread = threading.Thread(target=self._main, name="hilo-can-loop", daemon=True)

    # -- life ---------------------------------------------------------------------------
    def start(self) -> None:
        """Start the thread."""
        self.thread.start()

    def stop(self) -> None:
        """Stop the thread and wait for it (not from the thread itself)."""
        self._stop.set()
        if self.thread.is_alive() and self.thread is not threading.current_thread():
            self.thread.join(timeout=1.0)

    def begin(self, run: TrialRun) -> None:
        """Hand a trial to the loop; the device is enabled (the caller's thread)."""
        now = time.perf_counter()
        self.last_frame[:] = self.clock()
        self.last_poke = now
        self.unanswered = 0
        run.started = self.clock()
        self.run = run
        if self.lockstep:
            self.device_time.step()
        self.driver.send_control(enable=True, run=run)

    def drain(self, timeout: float) -> bool:
        """Between trials: wait until the loop has handled every frame received so far.

        Lock-step: the device answers a trial's last Sync with one more set of joint
        states. Once the device has processed the disable after it (the driver waits for
        that), the set is in the host's receive queue, but a loop starved of CPU may not
        have read it; read during the next trial, it would be taken for that trial's first
        sample (same counter as the device's answer to the enable). False if the loop did
        not get to it within ``timeout`` (wall seconds, a hang guard) or is not running.
        """
        if not self.thread.is_alive():
            return False
        done = threading.Event()
        with self._drains_lock:
            self._drains.append(done)
        return done.wait(timeout)

    def _drain_received(self) -> None:
        """Handle every frame already received (never waits), then release the callers."""
        with self._drains_lock:
            waiting, self._drains = self._drains, []
        while (msg := self.recv(0.0)) is not None:
            self.dispatch(msg, time.perf_counter())
        for done in waiting:
            done.set()

    def end(self) -> TrialRun | None:
        """Take the trial back; from now on the loop sends no command for it."""
        run, self.run = self.run, None
        return run

    def _main(self) -> None:
        watchdog = self.driver.watchdog
        try:
            while not self._stop.is_set():
                if watchdog is not None:
                    watchdog.loop_alive()
                msg = self.recv(self._timeout(time.perf_counter()))
                now = time.perf_counter()
                if msg is not None:
                    self.dispatch(msg, now)
                self.on_time(now)
                if self._drains:
                    self._drain_received()
        except Exception as exc:
            log.exception("the CAN host loop crashed")
            self.driver.safety.trip(Fault(FaultKind.loop_crashed,
                                          f"host loop raised {type(exc).__name__}: {exc}"))

    def _timeout(self, now: float) -> float:
        due = [now + POLL_S, self.last_heartbeat_sent + self.driver.options.heartbeat_period_s]
        run = self.run
        if run is not None and run.open is not None:
            due.append(run.open.first + self._wait)
        elif run is not None and self.lockstep:
            due.append(self.last_poke + self._wait)
        return max(min(due) - now, 0.0)

    # -- frames -------------------------------------------------------------------------
    def dispatch(self, msg: Any, now: float) -> None:
        """Handle one received frame."""
        if msg.is_error_frame:
            self._error_frame(now)
            return
        route = self.layout.route.get((msg.arbitration_id, msg.is_extended_id))
        if route is None:
            return
        role, joint = route
        if role == "joint_state":
            assert joint is not None
            run = self.run
            if run is not None and msg.timestamp > 0:
                run.frame_stamp = msg.timestamp
                run.lateness.append(time.time() - msg.timestamp)
                if msg.timestamp < run.not_before:
                    run.counts["stale_frames"] += 1
            self._joint_state(self.layout.decode_joint_state(msg, joint), now)
        elif role == "packed":  # several joints per frame (docs/can.md §11)
            self._packed(msg, now)
        elif role == "device_heartbeat":
            self.last_device_heartbeat = self._heartbeat_clock()
            state = self.layout.codecs["device_heartbeat"].decode(msg.data)  # type: ignore[union-attr]
            self.device_state = DEVICE_STATES.get(int(state.get("state", 0)), "unknown")
            self.device_state_at = now
            self.device_heard.set()
        elif role == "fault":
            f = self.layout.codecs["fault"].decode(msg.data)  # type: ignore[union-attr]
            code = int(f.get("code", 0))
            name = self.layout.fault_codes.get(code, f"code {code}")
            joint_name = self.layout.joint_of_id(int(f.get("joint", 0)))
            self.device_fault_at = now
            self.device_heard.set()
            kind = FaultKind.emergency_stop if name == "EMERGENCY_STOP" else \
                FaultKind.device_fault
            self.driver.safety.trip(Fault(kind, f"device fault {name} ({joint_name})",
                                          "device"))
        elif role == "emergency_stop":
            self.driver.safety.trip(Fault(FaultKind.emergency_stop,
                                          "emergency stop from the device", "device"))

    def _packed(self, msg: Any, now: float) -> None:
        states, fault = self.layout.decode_packed(msg)
        if fault is not None:
            self.device_heard.set()
            self.driver.safety.trip(Fault(FaultKind.device_fault,
                                          f"device fault {fault} (status)", "device"))
        run = self.run
        if states and run is not None and msg.timestamp > 0:
            run.frame_stamp = msg.timestamp
            run.lateness.append(time.time() - msg.timestamp)
            if msg.timestamp < run.not_before:
                run.counts["stale_frames"] += len(states)
        for s in states:
            self._joint_state(s, now)

    def _joint_state(self, s: JointState, now: float) -> None:
        self.device_heard.set()
        self.unanswered = 0
        self.last_frame[s.joint] = self.clock()
        if s.counter is not None:
            self.device_counter = s.counter
        leg, j = divmod(s.joint, 2)
        run = self.run
        if run is None:
            self.angle[leg, j] = s.angle
            self.velocity[leg, j] = s.velocity or 0.0
            self.known[s.joint] = True
            if s.estopped and self.driver.safety.state == SafetyState.armed:
                self.driver.safety.trip(Fault(FaultKind.emergency_stop,
                                              "the device reports an emergency stop", "device"))
            return
        tick = run.accept(s, now)
        if tick is not None:
            self.process(run, tick)

    def _error_frame(self, now: float) -> None:
        run = self.run
        if run is not None:
            run.counts["error_frames"] += 1
        now = self.clock()  # error frames per second of device time
        self.error_times = [t for t in self.error_times if now - t < 1.0] + [now]
        if len(self.error_times) > self.driver.options.error_frame_limit:
            self.driver.safety.trip(Fault(FaultKind.bus_error,
                                          f"{len(self.error_times)} error frames within 1 s"))

    # -- one sample -----------------------------------------------------------------------
    def process(self, run: TrialRun, tick: Tick) -> None:
        """Controller and torque commands for one tick; the last tick ends the trial."""
        self.ticks_answered += 1
        if tick.index < run.n:
            self._command(run, tick)
        if tick.index >= run.n - 1:
            run.finish(self.driver.safety.state == SafetyState.armed)

    def _command(self, run: TrialRun, tick: Tick) -> None:
        for j, s in tick.states.items():
            leg, joint = divmod(j, 2)
            self.angle[leg, joint] = s.angle
            self.velocity[leg, joint] = s.velocity or 0.0
            self.known[j] = True
            if s.enabled:
                run.enabled_seen = True
            if run.enabled_seen and (s.faulted or s.estopped):
                kind = FaultKind.emergency_stop if s.estopped else FaultKind.device_fault
                self.driver.safety.trip(Fault(kind, f"{self.layout.joint_name(j)} reports "
                                              f"{'an emergency stop' if s.estopped else 'a fault'}",
                                              "device"))
        safety = self.driver.safety
        if not self.known.all():  # a joint never heard yet: no command for this tick
            run.counts["skipped_ticks"] += 1
            return
        if safety.check_joint_state(self.angle, self.velocity):
            return
        torque, reference, error, phase = run.controller.step(self.angle)
        safe = self.driver.limit_torque(torque, self.period)
        frames = self.layout.torque_frames(safe, tick.counter, enable=True)
        if not self.driver.send_commands(frames, run):
            return
        if self.lockstep:
            self.device_time.step()
            self.driver.send_sync(tick.counter, run)
            self.last_poke = time.perf_counter()
        sent = time.perf_counter()
        if not self.lockstep and sent - tick.first > self.period:
            run.counts["missed_deadlines"] += 1
        watchdog = self.driver.watchdog
        if watchdog is not None:
            watchdog.joint_state()
        run.record(tick, self.angle, reference, error, safe, float(phase[run.trained]), sent)

    # -- time ---------------------------------------------------------------------------
    def on_time(self, now: float) -> None:
        """Deadlines, resyncs, heartbeats and the per-joint state timeout.

        ``now`` is wall time (``perf_counter``), for the waits; the timeouts are in
        :attr:`clock` (device time in lock-step).
        """
        o = self.driver.options
        device_now = self.clock()
        if (now - self.last_heartbeat_sent >= o.heartbeat_period_s or (
                self.lockstep and device_now - self.last_heartbeat_device >= o.heartbeat_period_s)):
            self.last_heartbeat_sent = now  # lock-step: every period of wall and device time
            self.last_heartbeat_device = device_now
            self.heartbeat_counter = (self.heartbeat_counter + 1) % 256
            state = HOST_STATES["armed" if self.driver.safety.state == SafetyState.armed
                                else "faulted"]
            self.driver.send_frame(self.layout.frame("host_heartbeat", state=state,
                                                     counter=self.heartbeat_counter))
        heartbeat_now = self._heartbeat_clock()
        if (self.layout.codecs["device_heartbeat"] is not None and self.device_heard.is_set()
                and heartbeat_now - self.last_device_heartbeat > o.heartbeat_timeout_s
                and self.driver.safety.state == SafetyState.armed):
            self.driver.safety.trip(Fault(FaultKind.heartbeat_timeout,
                                          f"no device heartbeat for "
                                          f"{heartbeat_now - self.last_device_heartbeat:.3f} s"
                                          f"{self._unit}", "host"))
        run = self.run
        if run is None or run.finished.is_set():
            return
        if run.open is not None and now - run.open.first >= self._wait:
            if self.can_reask and len(run.open.states) < 4:
                self._reask(run, now)
            else:
                self.process(run, run.close())
        elif self.lockstep and run.open is None and now - self.last_poke >= self._wait:
            self._resync(run, now)
        device_now = self.clock()
        timeout = self.driver.context.limits.state_timeout_s
        if (not run.enabled_seen and self.layout.state_has("enabled")
                and device_now - run.started > timeout + self.period + TIME_EPS):
            self.driver.safety.trip(Fault(FaultKind.device_fault, "the device did not enable "
                                          f"within {timeout + self.period:.3f} s{self._unit}",
                                          "host"))
        stale = device_now - self.last_frame > timeout + TIME_EPS
        if stale.any():
            joint = self.layout.joint_name(int(np.argmax(stale)))
            self.driver.safety.trip(Fault(
                FaultKind.joint_state_timeout,
                f"no joint state from {joint} for {device_now - self.last_frame.min():.3f} s"
                f"{self._unit} (> {timeout} s)", "host"))
        if self.driver.safety.state != SafetyState.armed:
            run.finish(False)

    def _heartbeat_clock(self) -> float:
        """The clock of the device-heartbeat timeout: wall time, or in lock-step the ticks
        the device answered (a silent device is the joint-state timeout's, on :attr:`clock`)."""
        return self.ticks_answered * self.period if self.lockstep else self.clock()

    @property
    def _wait(self) -> float:
        """How long to wait for the device before going on (lock-step: asking again).

        Lock-step: ``lockstep_wait_s``, doubled each time in a row the device did not
        answer, up to :data:`LOCKSTEP_WAIT_MAX_S`. Each request asked again is a period of
        device time, so a device starved of CPU must not be asked too often: with waits
        growing by ``lockstep_wait_s`` (2 ms in a fault test) a device silent for 0.11 s
        of wall time made the 0.1-s state timeout (CI, saturated); doubled, it takes about
        2 s. A device that never answers is still a fault after the same number of
        periods, later in wall time.
        """
        if not self.lockstep:
            return self.deadline
        grown = self.deadline * 2.0 ** min(self.unanswered, 30)
        return max(self.deadline, min(grown, LOCKSTEP_WAIT_MAX_S))

    @property
    def _unit(self) -> str:
        """How a fault message names the time it counted."""
        return " of device time" if self.lockstep else ""

    def _reask(self, run: TrialRun, now: float) -> None:
        """Lock-step: a tick's frames are missing; ask for the device's states again."""
        tick = run.open
        assert tick is not None
        run.counts["resyncs"] += 1
        tick.first = now  # wait again
        self.last_poke = now
        self.unanswered += 1
        self.device_time.step()
        self.driver.send_sync((tick.counter - 1) % run.modulus, run)

    def _resync(self, run: TrialRun, now: float) -> None:
        """Lock-step: the device did not answer; ask again (states lost, or Sync lost)."""
        run.counts["resyncs"] += 1
        self.last_poke = now
        self.unanswered += 1
        self.device_time.step()
        if run.last_counter is None:
            self.driver.send_control(enable=True, run=run)
        else:
            self.driver.send_sync(run.last_counter, run)
