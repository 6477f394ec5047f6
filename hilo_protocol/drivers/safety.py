"""The safety envelope every driver shares: limits, the fault latch, the ramp, watchdogs.

:class:`SafetyEnvelope` decides what may reach the hardware. It is thread-safe: the host
loop, the watchdog, the engine and the operator's console may all call it at once.

States (:class:`SafetyState`):

* ``armed`` — commands pass, clamped to the limits. At the start of every trial, and so
  after every (re-)arming, torque returns through a linear ramp over ``ramp_s`` seconds
  of commanded time.
* ``faulted`` — latched by the first fault (non-finite command, angle or velocity out of
  range, a watchdog, the device's fault or emergency stop, the operator's emergency stop,
  a bus error). Every command becomes zero torque; pending commands are discarded; only
  an explicit :meth:`SafetyEnvelope.arm` clears it.

Re-arming restores every guard: the envelope tells its arm listeners
(:meth:`SafetyEnvelope.add_arm_listener`), and the :class:`Watchdog` is one — its own
latch, which keeps it from tripping again and again over one stall, is cleared too, so
the next stall after a re-arm is caught like the first.

:class:`Watchdog` is a thread that sees what a driver's loop cannot report itself: joint
states that stopped coming and a host loop that stalled or died. Its timeouts are in its
own clock: wall seconds (``time.monotonic``) in real time; in lock-step with a simulated
device the driver gives it the device's time (:meth:`Watchdog.use_clock`), so a busy
machine, which slows host and device alike, can never trip it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


class SafetyState(StrEnum):
    """Whether commands may reach the device."""

    armed = "armed"
    faulted = "faulted"


class FaultKind(StrEnum):
    """Why the envelope went to the safe state."""

    non_finite = "non_finite"  # a NaN or infinite stiffness, torque or joint state
    angle_limit = "angle_limit"
    velocity_limit = "velocity_limit"
    joint_state_timeout = "joint_state_timeout"  # no joint state for state_timeout_s
    loop_stalled = "loop_stalled"  # the host loop did not iterate for loop_timeout_s
    loop_crashed = "loop_crashed"  # the host loop raised, or its thread ended
    heartbeat_timeout = "heartbeat_timeout"  # the device's heartbeat stopped
    device_fault = "device_fault"  # the device reported a fault
    emergency_stop = "emergency_stop"  # from the device or the operator
    bus_error = "bus_error"  # a send failed, or too many error frames
    driver_error = "driver_error"  # the driver's transport raised


@dataclass(frozen=True)
class Fault:
    """One fault: what, where it came from, and when (``time.monotonic()``)."""

    kind: FaultKind
    message: str
    source: str = "host"  # host | device | operator | watchdog
    at: float = field(default_factory=time.monotonic)

    def __str__(self) -> str:
        return f"{self.kind}: {self.message} (from {self.source})"

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form, for the journal."""
        return {"kind": str(self.kind), "message": self.message, "source": self.source}


FaultListener = Callable[[Fault], None]


@dataclass
class EnvelopeCounters:
    """What the envelope did during one trial (journaled with the trial)."""

    torque_clamps: int = 0
    stiffness_clamps: int = 0
    zeroed_commands: int = 0  # commands replaced by zero torque (faulted or non-finite)

    def to_dict(self) -> dict[str, int]:
        """Plain ints."""
        return {"torque_clamps": self.torque_clamps, "stiffness_clamps": self.stiffness_clamps,
                "zeroed_commands": self.zeroed_commands}


class SafetyEnvelope:
    """Limits every command and latches faults; see the module docstring.

    ``limits`` is a :class:`~hilo_protocol.device_context.DeviceLimits`. ``on_fault`` is
    called once per latched fault, outside the lock (the driver goes to its safe state
    there); listeners added with :meth:`add_listener` are told after it.
    """

    def __init__(self, limits: Any, on_fault: FaultListener) -> None:
        self.limits = limits
        self._on_fault = on_fault
        self._lock = threading.RLock()
        self._state = SafetyState.armed
        self._fault: Fault | None = None
        self._history: list[Fault] = []
        self._listeners: list[FaultListener] = []
        self._arm_listeners: list[Callable[[], None]] = []
        self._ramp_elapsed = math.inf if limits.ramp_s <= 0 else 0.0
        self.counters = EnvelopeCounters()

    # -- state ------------------------------------------------------------------------
    @property
    def state(self) -> SafetyState:
        """``armed`` or ``faulted``."""
        return self._state

    @property
    def fault(self) -> Fault | None:
        """The latched fault (None while armed)."""
        return self._fault

    @property
    def history(self) -> list[Fault]:
        """Every fault latched since the driver was created, in order."""
        with self._lock:
            return list(self._history)

    @property
    def ramp(self) -> float:
        """The torque scale of the ramp after arming, in [0, 1]."""
        ramp_s = self.limits.ramp_s
        return 1.0 if ramp_s <= 0 else min(1.0, self._ramp_elapsed / ramp_s)

    def add_listener(self, listener: FaultListener) -> None:
        """Call ``listener(fault)`` for every fault latched from now on (any thread)."""
        with self._lock:
            self._listeners.append(listener)

    def add_arm_listener(self, listener: Callable[[], None]) -> None:
        """Call ``listener()`` after every :meth:`arm` (guards that latch on their own)."""
        with self._lock:
            self._arm_listeners.append(listener)

    def arm(self) -> None:
        """Clear the latch (the operator's explicit re-arm); torque ramps up again.

        Every arm listener (the watchdog) is re-armed too, before this returns.
        """
        with self._lock:
            if self._fault is not None:
                log.warning("re-armed after %s", self._fault)
            self._state = SafetyState.armed
            self._fault = None
            self._ramp_elapsed = 0.0 if self.limits.ramp_s > 0 else math.inf
            listeners = list(self._arm_listeners)
        for listener in listeners:
            listener()

    def trip(self, fault: Fault) -> bool:
        """Latch ``fault`` (the first one wins); True if this call latched it."""
        with self._lock:
            if self._state == SafetyState.faulted:
                log.info("further fault while faulted: %s", fault)
                return False
            self._state = SafetyState.faulted
            self._fault = fault
            self._history.append(fault)
            listeners = list(self._listeners)
        log.error("safety fault, going to the safe state: %s", fault)
        try:
            self._on_fault(fault)
        finally:
            for listener in listeners:
                try:
                    listener(fault)
                except Exception:  # a listener must never keep the others from hearing
                    log.exception("fault listener failed")
        return True

    def begin_trial(self) -> None:
        """Reset the per-trial counters; torque ramps up from zero again.

        Every trial starts with the ramp, so a trial runs the same whether it follows
        another, a break, a restart or a re-arm (a resumed day equals an uninterrupted one).
        """
        self.counters = EnvelopeCounters()
        with self._lock:
            self._ramp_elapsed = 0.0 if self.limits.ramp_s > 0 else math.inf

    # -- commands ---------------------------------------------------------------------
    def limit_stiffness(self, stiffness: np.ndarray) -> np.ndarray | None:
        """Stiffness within ``[0, max_stiffness]``, or None (and a fault) if not finite."""
        k = np.array(stiffness, dtype=float).reshape(2, 2)
        if not np.all(np.isfinite(k)):
            self.trip(Fault(FaultKind.non_finite, f"stiffness {k.tolist()} is not finite"))
            return None
        clamped = np.clip(k, 0.0, self.limits.max_stiffness)
        if not np.array_equal(clamped, k):
            self.counters.stiffness_clamps += 1
            log.warning("stiffness %s clamped to %s Nm/rad", k.tolist(), clamped.tolist())
        return clamped

    def limit_torque(self, torque: np.ndarray, dt: float) -> np.ndarray:
        """The torque that may be sent for one command period of ``dt`` seconds.

        Zero while faulted; zero and a fault if any value is not finite; otherwise
        clamped to ``±max_torque`` and scaled by the ramp (which advances by ``dt``).
        """
        u = np.array(torque, dtype=float)
        with self._lock:
            if self._state != SafetyState.armed:
                self.counters.zeroed_commands += 1
                return np.zeros_like(u)
        if not np.all(np.isfinite(u)):
            self.counters.zeroed_commands += 1
            self.trip(Fault(FaultKind.non_finite, f"torque {u.tolist()} is not finite"))
            return np.zeros_like(u)
        limit = self.limits.max_torque
        clamped = np.clip(u, -limit, limit)
        if not np.array_equal(clamped, u):
            self.counters.torque_clamps += 1
            log.warning("torque %s clamped to ±%g Nm", u.tolist(), limit)
        with self._lock:
            scale = self.ramp
            self._ramp_elapsed += max(float(dt), 0.0)
            if self._state != SafetyState.armed:  # a fault latched meanwhile
                return np.zeros_like(u)
        return clamped * scale

    def check_joint_state(self, angle: np.ndarray, velocity: np.ndarray | None = None
                          ) -> Fault | None:
        """Trip and return a fault if a joint state is not finite or outside the limits.

        ``angle`` and ``velocity`` are (2 legs, 2 joints) in rad and rad/s.
        """
        q = np.asarray(angle, dtype=float).reshape(2, 2)
        fault = None
        if not np.all(np.isfinite(q)):
            fault = Fault(FaultKind.non_finite, f"joint angle {q.tolist()} is not finite",
                          "device")
        else:
            lo = np.array([self.limits.hip_angle[0], self.limits.knee_angle[0]])
            hi = np.array([self.limits.hip_angle[1], self.limits.knee_angle[1]])
            out = (q < lo) | (q > hi)
            if out.any():
                leg, joint = (int(i) for i in np.argwhere(out)[0])
                fault = Fault(FaultKind.angle_limit,
                              f"{('left', 'right')[leg]} {('hip', 'knee')[joint]} at "
                              f"{_deg(q[leg, joint])} outside "
                              f"[{_deg(lo[joint])}, {_deg(hi[joint])}]",
                              "device")
        if fault is None and velocity is not None:
            v = np.asarray(velocity, dtype=float).reshape(2, 2)
            if not np.all(np.isfinite(v)):
                fault = Fault(FaultKind.non_finite, f"joint velocity {v.tolist()} is not "
                              "finite", "device")
            elif np.any(np.abs(v) > self.limits.max_velocity):
                fault = Fault(FaultKind.velocity_limit,
                              f"joint velocity {_deg(float(np.abs(v).max()))}/s above "
                              f"{_deg(self.limits.max_velocity)}/s", "device")
        if fault is not None:
            self.trip(fault)
        return fault


def _deg(radians: float) -> str:
    """An angle for a message, in degrees (radians beyond any physical range)."""
    r = float(radians)
    return f"{math.degrees(r):.1f}°" if abs(r) < 1e6 else f"{r:.3g} rad"


@dataclass(frozen=True)
class WatchdogSettings:
    """Timeouts of the watchdog (seconds of its clock) and how often it checks (wall)."""

    state_timeout_s: float = 0.1
    loop_timeout_s: float = 0.1
    period_s: float = 0.005


class Watchdog:
    """A thread that trips the envelope when joint states or the host loop go quiet.

    The driver's loop calls :meth:`loop_alive` on every iteration and
    :meth:`joint_state` for every joint state it handles; :meth:`supervise` names the
    loop's thread (its end is a crash) and :meth:`expect_joint_states` turns the state
    timeout on for a trial. Timeouts are checked every ``period_s``, so a fault is latched
    at most ``timeout + period_s`` after the last sign of life.

    Time is ``clock()`` — ``time.monotonic`` unless the driver passes another, or switches
    with :meth:`use_clock` (lock-step: device seconds, which stand still while the machine
    is busy, so a stall there is never a fault; a loop thread that ended still is).

    After tripping, the watchdog stays quiet (one fault per stall, not one per check) until
    :meth:`rearm` — which the envelope calls on every re-arm — or :meth:`supervise`.
    """

    def __init__(self, settings: WatchdogSettings, trip: Callable[[Fault], object],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self._trip = trip
        self._clock = clock
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._loop_thread: threading.Thread | None = None
        self._last_loop = clock()
        self._last_state = clock()
        self._expect_states = False
        self._stop = threading.Event()
        self.tripped: Fault | None = None

    def now(self) -> float:
        """The time in the watchdog's clock (what :meth:`check` compares against)."""
        return self._clock()

    def use_clock(self, clock: Callable[[], float]) -> None:
        """Count timeouts in ``clock`` from now on (lock-step: the device's time)."""
        with self._lock:
            self._clock = clock
            self._last_loop = self._last_state = clock()

    def start(self) -> None:
        """Start the watchdog thread (idempotent)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="hilo-watchdog", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop the watchdog thread and wait for it."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def supervise(self, loop_thread: threading.Thread | None) -> None:
        """Watch ``loop_thread`` (None: stop watching the loop)."""
        with self._lock:
            self._loop_thread = loop_thread
            self._last_loop = self._clock()
            self.tripped = None

    def rearm(self) -> None:
        """Watch again after a re-arm: the next stall, crash or silence trips again.

        The timestamps stay: a loop still stuck (or dead) at the re-arm trips at the next
        check, since re-arming does not make it alive.
        """
        with self._lock:
            self.tripped = None

    def expect_joint_states(self, expect: bool) -> None:
        """Turn the joint-state timeout on (during a trial) or off."""
        with self._lock:
            self._expect_states = expect
            self._last_state = self._clock()

    def loop_alive(self) -> None:
        """The loop iterated."""
        self._last_loop = self._clock()

    def joint_state(self) -> None:
        """A joint state arrived and was handled."""
        self._last_state = self._clock()

    def check(self, now: float | None = None) -> Fault | None:
        """One round of checks at ``now`` (the watchdog's clock, :meth:`now`, by default);
        trips and returns the fault found, if any."""
        now = self._clock() if now is None else now
        s = self.settings
        with self._lock:
            thread = self._loop_thread
            if thread is None or self.tripped is not None:
                return None
            fault = None
            if not thread.is_alive():
                fault = Fault(FaultKind.loop_crashed, f"host loop thread {thread.name} ended",
                              "watchdog")
            elif now - self._last_loop > s.loop_timeout_s:
                fault = Fault(FaultKind.loop_stalled,
                              f"host loop silent for {now - self._last_loop:.3f} s "
                              f"(> {s.loop_timeout_s} s)", "watchdog")
            elif self._expect_states and now - self._last_state > s.state_timeout_s:
                stuck = now - self._last_loop
                if stuck > min(s.state_timeout_s, s.loop_timeout_s) / 2:  # the loop's fault
                    fault = Fault(FaultKind.loop_stalled, f"host loop stuck for {stuck:.3f} s, "
                                  f"no joint state handled for {now - self._last_state:.3f} s",
                                  "watchdog")
                else:
                    fault = Fault(FaultKind.joint_state_timeout,
                                  f"no joint state for {now - self._last_state:.3f} s "
                                  f"(> {s.state_timeout_s} s)", "watchdog")
            if fault is None:
                return None
            self.tripped = fault
        self._trip(fault)
        return fault

    def _run(self) -> None:
        while not self._stop.wait(self.settings.period_s):
            try:
                self.check()
            except Exception:  # the watchdog itself must never die silently
                log.exception("watchdog check failed")
