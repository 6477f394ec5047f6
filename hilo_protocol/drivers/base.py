"""The device-driver seam: what every exoskeleton driver (simulated or real) provides.

The public methods of :class:`DeviceDriver` do the shared work — the safety envelope of
:mod:`hilo_protocol.drivers.safety`: stiffness and torque limits, non-finite values,
angle and velocity limits, the fault latch and explicit re-arm, the torque ramp, the
emergency stop and the watchdogs — and call one private method each driver implements
(``_run_trial``, ``_rest``, ``_safe_state``, ...), in the manner of python-can's
``BusABC.recv`` → ``_recv_internal``.

Arrays use anatomical order: legs ``(left, right)`` × joints ``(hip, knee)``.
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from hilo_protocol.controller import damping
from hilo_protocol.core_types import (
    JOINTS,
    LEGS,
    BlockCallback,
    SampleBlock,
    TrialCommand,
    TrialResult,
)
from hilo_protocol.device_context import DeviceContext, DeviceLimits
from hilo_protocol.drivers.safety import (
    Fault,
    FaultKind,
    FaultListener,
    SafetyEnvelope,
    SafetyState,
    Watchdog,
    WatchdogSettings,
)
from hilo_protocol.errors import StorageError, TrialRejected, interruption_in

#: The seam's names, the shared data types among them (defined in
#: :mod:`hilo_protocol.core_types` and :mod:`hilo_protocol.device_context`, re-exported
#: here so a driver imports everything it implements against from one module).
__all__ = [
    "JOINTS",
    "LEGS",
    "BlockCallback",
    "DeviceContext",
    "DeviceDriver",
    "DeviceLimits",
    "SampleBlock",
    "TrialAborted",
    "TrialCommand",
    "TrialResult",
]

log = logging.getLogger(__name__)


class TrialAborted(Exception):
    """Raised inside a driver's trial when the envelope faulted: stop at once."""


class DeviceDriver(ABC):
    """Base of every driver. Owns the safety envelope; drivers implement the transport.

    Safety, for every driver (see :mod:`hilo_protocol.drivers.safety` and docs/can.md):

    * :meth:`run_trial` refuses to run while faulted, clamps the stiffness (a non-finite
      stiffness is a fault, never sent), checks every block of samples against the
      limits, and returns ``completed=False`` with the fault when one latched during
      the trial. Drivers that command torque sample by sample pass every command
      through :meth:`limit_torque` (clamp, non-finite → zero and fault, ramp).
    * Any fault calls :meth:`_safe_state` at once, from whichever thread saw it, then
      the fault listeners. The latch holds until :meth:`arm`, which restores every guard
      (the watchdog's own latch too). After a safe state a driver sends nothing that
      could make the device apply torque until its next trial (docs/can.md §4).
    * Streaming drivers start the :class:`~hilo_protocol.drivers.safety.Watchdog`
      (:meth:`_start_watchdog`) and feed it from their loop.
    """

    #: Name of the driver in the registry.
    name: str = "abstract"
    #: The keys of ``device.options`` that change a trial's outcome (not only how it is
    #: carried or delivered): a study resumed with another value is a configuration
    #: change (:mod:`hilo_protocol.engine.drift`), like the limits or the cost.
    outcome_options: tuple[str, ...] = ()

    def __init__(self, context: DeviceContext) -> None:
        self.context = context
        self._closed = False
        self.safety = SafetyEnvelope(context.limits, self._on_fault)
        self.watchdog: Watchdog | None = None

    @classmethod  # noqa: B027 (a hook with a default)
    def check_profile(cls, options: dict[str, Any], limits: DeviceLimits, realtime: bool,
                      rate_hz: float = 100.0) -> None:
        """Refuse a bad profile before anything is written (``UserError`` naming the key).

        Called by the session before it creates the participant's folder; the default
        accepts anything (drivers without options).
        """

    # -- public API used by the engine -------------------------------------------------
    def start_day(self, day: int, state: dict[str, Any] | None) -> None:
        """Prepare for ``day``; ``state`` is the last :meth:`state` recorded (None if new)."""
        self._start_day(day, state)

    def state(self) -> dict[str, Any]:
        """JSON-serialisable state to restore after a restart (empty for real devices)."""
        return self._state()

    def run_trial(self, command: TrialCommand, on_block: BlockCallback | None = None
                  ) -> TrialResult:
        """Run one trial at the limited stiffness; ``on_block`` sees samples as they come.

        Returns ``completed=False`` (with ``fault``) if the envelope is faulted before or
        during the trial; :class:`~hilo_protocol.errors.TrialRejected`,
        :class:`~hilo_protocol.errors.StorageError` (the recording failed: not the
        device's fault) and interrupts raised by ``on_block`` pass through after the
        safe state.
        """
        fault = self.safety.fault
        if fault is not None:
            return self._not_run(command, f"device faulted ({fault}); re-arm first")
        self.safety.begin_trial()
        stiffness = self.safety.limit_stiffness(command.stiffness)
        if stiffness is None:
            return self._not_run(command, str(self.safety.fault))
        safe = TrialCommand(step_id=command.step_id, duration_s=command.duration_s,
                            stiffness=stiffness, assisted=command.assisted, seed=command.seed)
        seen: list[SampleBlock] = []

        def guarded(block: SampleBlock) -> None:
            self._check_block(block)
            seen.append(block)
            if on_block is not None:
                on_block(block)
            if self.safety.state != SafetyState.armed:
                raise TrialAborted(str(self.safety.fault))

        try:
            result = self._run_trial(safe, guarded)
        except TrialAborted:
            result = self._partial(safe, seen)
        except (TrialRejected, StorageError):
            self.safe_state()
            raise
        except Exception as exc:
            stop = interruption_in(exc)
            if stop is not None:  # a stop wrapped on its way (e.g. during an import): no fault
                self.safe_state()
                raise stop from exc
            log.exception("driver %s failed during trial %s", self.name, command.step_id)
            self.safety.trip(Fault(FaultKind.driver_error, f"{type(exc).__name__}: {exc}"))
            result = self._partial(safe, seen)
        except BaseException:  # Ctrl-C, SIGTERM, the operator's stop
            self.safe_state()
            raise
        return self._finish(self._count_lost(result, safe))

    def rest(self, duration_s: float) -> None:
        """The participant rests (a break) for ``duration_s`` seconds, device unloaded.

        This updates the device's own model of the break (a simulator's recovery); it
        returns at once — the engine keeps the break's time on its clock.
        """
        self._rest(duration_s)

    def safe_state(self) -> None:
        """Zero torque at once. Always safe to call; not a fault (nothing to re-arm)."""
        self._safe_state()

    def arm(self) -> None:
        """The operator's explicit re-arm after a fault: clear the latch, ramp torque up.

        A new driver starts armed (starting a session is the operator's arming); after
        a fault nothing but this clears the latch. The driver first tells the device
        (:meth:`_arm`), which may refuse with :class:`~hilo_protocol.errors.DeviceFault`
        (e.g. its emergency-stop button is still pressed); the latch then stays. The
        watchdog is re-armed with the envelope, so the next stall is caught like the first.
        """
        self._arm()
        self.safety.arm()

    def emergency_stop(self, reason: str = "emergency stop", source: str = "operator") -> None:
        """Safe state at once and latch a fault; callable from any thread."""
        self.safety.trip(Fault(FaultKind.emergency_stop, reason, source))

    def add_fault_listener(self, listener: FaultListener) -> None:
        """Call ``listener(fault)`` from the thread that saw it, for every fault latched."""
        self.safety.add_listener(listener)

    @property
    def faulted(self) -> bool:
        """True while a fault is latched (until :meth:`arm`)."""
        return self.safety.state == SafetyState.faulted

    def close(self) -> None:
        """Go to the safe state and release the device. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._safe_state()
        finally:
            if self.watchdog is not None:
                self.watchdog.stop()
            self._close()

    def __enter__(self) -> DeviceDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- safety envelope ---------------------------------------------------------------
    def clamp_stiffness(self, stiffness: np.ndarray) -> np.ndarray:
        """Stiffness within ``[0, max_stiffness]``; non-finite values become 0 (logged)."""
        k = np.array(stiffness, dtype=float).reshape(2, 2)
        bad = ~np.isfinite(k)
        if bad.any():
            log.warning("non-finite stiffness %s replaced by 0", k.tolist())
            k[bad] = 0.0
        clamped = np.clip(k, 0.0, self.context.limits.max_stiffness)
        if not np.array_equal(clamped, k):
            log.warning("stiffness %s clamped to %s", k.tolist(), clamped.tolist())
        return clamped

    def clamp_torque(self, torque: np.ndarray) -> np.ndarray:
        """Torque within ``±max_torque``; non-finite values become 0 (for simulated samples)."""
        u = np.nan_to_num(np.asarray(torque, dtype=float), nan=0.0, posinf=0.0, neginf=0.0)
        limit = self.context.limits.max_torque
        return np.clip(u, -limit, limit)

    def limit_torque(self, torque: np.ndarray, dt: float) -> np.ndarray:
        """The torque a driver may send for the next ``dt`` seconds (see the envelope)."""
        return self.safety.limit_torque(torque, dt)

    def _check_block(self, block: SampleBlock) -> None:
        """Trip on samples outside the limits: non-finite, angle range, torque magnitude."""
        if len(block) == 0:
            return
        limits = self.context.limits
        angle = np.asarray(block.angle, dtype=float)
        flat = angle.reshape(-1)  # (sample, leg, joint) in order: a view of a block
        lo, hi = self._angle_bounds(limits, flat.size)
        inside = np.greater_equal(flat, lo)  # NaN compares False
        inside &= np.less_equal(flat, hi)
        if not inside.all():
            bad = ~inside.reshape(angle.shape).all(axis=(1, 2))
            self.safety.check_joint_state(angle[int(np.argmax(bad))])
            return
        torque = np.asarray(block.torque, dtype=float)
        if not np.less_equal(np.abs(torque), limits.max_torque * (1 + 1e-9)).all():  # NaN too
            self.safety.trip(Fault(FaultKind.driver_error, "the device reported torque "
                                   f"outside ±{limits.max_torque:g} Nm"))

    def _angle_range(self, limits: DeviceLimits) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) joint angles (hip, knee) of ``limits``, built once per limits object."""
        cached = getattr(self, "_angle_range_of", None)
        if cached is None or cached[0] is not limits:
            cached = (limits, np.array([limits.hip_angle[0], limits.knee_angle[0]]),
                      np.array([limits.hip_angle[1], limits.knee_angle[1]]))
            self._angle_range_of = cached
        return cached[1], cached[2]

    def _angle_bounds(self, limits: DeviceLimits, size: int) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_angle_range` repeated for ``size`` flat (sample, leg, joint) angles:
        one comparison along a block, not numpy's slow loops over two joints."""
        cached = getattr(self, "_angle_bounds_of", None)
        if cached is None or cached[0] is not limits or cached[1] != size:
            lo, hi = self._angle_range(limits)
            cached = (limits, size, np.tile(lo, size // 2), np.tile(hi, size // 2))
            self._angle_bounds_of = cached
        return cached[2], cached[3]

    def _start_watchdog(self) -> Watchdog:
        """Start the watchdog (streaming drivers, once their loop runs)."""
        limits = self.context.limits
        if self.watchdog is None:
            self.watchdog = Watchdog(WatchdogSettings(limits.state_timeout_s,
                                                      limits.loop_timeout_s),
                                     self.safety.trip)
            self.safety.add_arm_listener(self.watchdog.rearm)  # every re-arm restores it
            self.watchdog.start()
        return self.watchdog

    def _on_fault(self, fault: Fault) -> None:
        """A fault latched: the safe state first, then the driver's own reaction."""
        try:
            self._safe_state()
        except Exception:
            log.exception("safe state after %s failed", fault)
        finally:
            self._fault_latched(fault)

    def _not_run(self, command: TrialCommand, reason: str) -> TrialResult:
        zeros = np.zeros((2, 2))
        return TrialResult(SampleBlock.concatenate([]), zeros, zeros, completed=False,
                           fault=reason, diagnostics={"refused": reason})

    def _partial(self, command: TrialCommand, seen: list[SampleBlock]) -> TrialResult:
        k = command.stiffness if command.assisted else np.zeros((2, 2))
        b = damping(k, self.context.controller.critical_damping)
        return TrialResult(SampleBlock.concatenate(seen), k.copy(), b, completed=False)

    def _count_lost(self, result: TrialResult, command: TrialCommand) -> TrialResult:
        """A trial that ended but lost more samples than ``device.limits.max_lost_fraction``
        allows (ticks the device or the loop dropped) is not completed: its cost would be
        scored on what is left. The samples lost are journaled with every trial."""
        expected = max(round(command.duration_s * self.context.rate_hz), 0)
        lost = max(expected - len(result.samples), 0)
        result.diagnostics = {**result.diagnostics, "lost_samples": lost}
        fraction = self.context.limits.max_lost_fraction
        if result.completed and lost > math.floor(fraction * expected + 1e-9):
            result.completed = False
            result.fault = (f"lost {lost} of {expected} samples ({lost / expected:.1%}; "
                            f"device.limits.max_lost_fraction allows {fraction:.1%})")
            log.warning("trial %s: %s", command.step_id, result.fault)
        return result

    def _finish(self, result: TrialResult) -> TrialResult:
        fault = self.safety.fault
        diagnostics = {**result.diagnostics, **self.safety.counters.to_dict()}
        if fault is not None:
            result.completed = False
            result.fault = str(fault)
            diagnostics["fault"] = fault.to_dict()
        result.diagnostics = diagnostics
        return result

    # -- what a driver implements ------------------------------------------------------
    def _start_day(self, day: int, state: dict[str, Any] | None) -> None:  # noqa: B027
        """Default: nothing to prepare."""

    def _state(self) -> dict[str, Any]:
        return {}

    @abstractmethod
    def _run_trial(self, command: TrialCommand, on_block: BlockCallback | None) -> TrialResult:
        """Run the (already limited) command and return its samples.

        ``on_block`` raises :class:`TrialAborted` once the envelope faulted; a driver
        that streams should also stop when :attr:`faulted` turns true between blocks.
        """

    def _rest(self, duration_s: float) -> None:  # noqa: B027
        """Default: nothing to model."""

    @abstractmethod
    def _safe_state(self) -> None:
        """Zero torque on every joint. Called from any thread, possibly concurrently."""

    def _arm(self) -> None:  # noqa: B027
        """Tell the device to clear its fault; raise ``DeviceFault`` if it refuses."""

    def _fault_latched(self, fault: Fault) -> None:  # noqa: B027
        """Default: nothing beyond the safe state (e.g. discard queued frames)."""

    def _close(self) -> None:  # noqa: B027
        """Release transport resources."""
