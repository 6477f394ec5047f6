"""The one assist-as-needed path controller (paper, Eqs. 2–5): a sampled-data controller.

What a real device's host runs (the paper: Simulink at 100 Hz, torques sent to the
Exo-H3), and what the simulator and the CAN host both run, sample by sample. At sample
``n``, from the measured pose ``q_n``:

1. ``q_ref,n`` = the closest point of the closed reference path
   (:mod:`hilo_protocol.path_tracker`);
2. ``Δq_n`` = :func:`dead_band` of ``q_ref,n − q_n`` per joint (Eq. 3);
3. ``Δq̇_n`` = the backward difference ``(Δq_n − Δq_{n−1})/dt`` through a first-order
   low-pass at ``error_rate_cutoff_hz`` (:func:`filtered_error_rate`; the first sample of
   a trial has ``Δq_{−1} = Δq_0`` and a zero filtered rate);
4. ``u_n`` = :func:`saturate` ``(K·Δq_n + B·Δq̇_n)`` at the torque limit, ``B = c_cr·√K``
   (Eqs. 4–5), held over the period (zero-order hold) until sample ``n + 1``.

Why the low-pass: ``B = 10·√K`` reaches 200 N·m·s/rad at ``K = 400``; a raw backward
difference held for ``dt = 10 ms`` on a 0.25 kg·m² knee is an explicit loop with
``B·dt/I = 8`` — it diverges (stable needs about < 2). Filtering the difference at
:data:`DEFAULT_ERROR_RATE_CUTOFF_HZ` keeps the loop stable over the whole stiffness box
for the whole participant population (docs/simulator.md, "Controller").

Units: angles in radians, stiffness ``K`` in Nm/rad, damping ``B`` in Nm·s/rad, torque in
Nm. Arrays carry joints on the last axis; any leading axes (samples, legs) broadcast.
The compiled simulator inlines these operations in the same order; tests prove its
torques bit-identical to :class:`ControllerState` on the same poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Default cutoff (Hz) of the error-rate low-pass (docs/simulator.md, "Controller").
DEFAULT_ERROR_RATE_CUTOFF_HZ = 8.0


def dead_band(error: np.ndarray, radius: float) -> np.ndarray:
    """Eq. 3: zero inside ``±radius``, shifted towards zero by ``radius`` outside."""
    error = np.asarray(error, dtype=float)
    shifted: np.ndarray = np.where(error > radius, error - radius,
                                   np.where(error < -radius, error + radius, 0.0))
    return shifted


def damping(stiffness: np.ndarray, critical_damping: float) -> np.ndarray:
    """Eq. 5: ``B = c_cr · √K`` (stiffness below zero is treated as zero)."""
    b: np.ndarray = critical_damping * np.sqrt(np.maximum(np.asarray(stiffness, dtype=float), 0.0))
    return b


def assistance_torque(stiffness: np.ndarray, damping_: np.ndarray, error: np.ndarray,
                      error_rate: np.ndarray) -> np.ndarray:
    """Eq. 4: ``u_r = K·Δq + B·Δq̇`` for diagonal ``K`` and ``B``."""
    torque: np.ndarray = np.asarray(stiffness) * error + np.asarray(damping_) * error_rate
    return torque


def saturate(torque: np.ndarray, limit: float) -> np.ndarray:
    """Clip assistance torque to ``±limit`` Nm."""
    clipped: np.ndarray = np.clip(torque, -limit, limit)
    return clipped


def error_rate_gain(cutoff_hz: float, rate_hz: float) -> float:
    """The low-pass's gain per sample, ``α = dt/(τ + dt)``, ``τ = 1/(2π·f_c)`` (1: none).

    A cutoff of 0 (or below) means no filter: the raw backward difference.
    """
    dt = 1.0 / float(rate_hz)
    tau = 0.0 if cutoff_hz <= 0 else 1.0 / (2.0 * math.pi * float(cutoff_hz))
    return dt / (tau + dt)


def filtered_error_rate(error: np.ndarray, previous_error: np.ndarray,
                        previous_rate: np.ndarray, dt: float, gain: float) -> np.ndarray:
    """``Δq̇_n = Δq̇_{n−1} + α·((Δq_n − Δq_{n−1})/dt − Δq̇_{n−1})``."""
    raw = (np.asarray(error, dtype=float) - previous_error) / dt
    rate: np.ndarray = previous_rate + gain * (raw - previous_rate)
    return rate


@dataclass(frozen=True)
class ControllerSettings:
    """Parameters of the path controller shared by every driver.

    ``dead_band_rad`` is the dead band radius ``r_db`` (the paper gives no value),
    ``critical_damping`` is ``c_cr``, ``torque_limit`` saturates the assistance and
    ``error_rate_cutoff_hz`` is the cutoff of the error-rate low-pass (0: unfiltered).
    """

    dead_band_rad: float
    critical_damping: float
    torque_limit: float
    error_rate_cutoff_hz: float = DEFAULT_ERROR_RATE_CUTOFF_HZ


class ControllerState:
    """One trial's controller: gains, and the previous error and its filtered rate.

    :meth:`step` is the whole sampled-data controller for one sample of every joint
    (shape ``(..., 2)``, e.g. ``(2 legs, 2 joints)``), given the sample's reference point.
    """

    def __init__(self, settings: ControllerSettings, rate_hz: float,
                 stiffness: np.ndarray, torque_limit: float | None = None) -> None:
        self.settings = settings
        self.dt = 1.0 / float(rate_hz)
        self.stiffness = np.asarray(stiffness, dtype=float)
        self.damping = damping(self.stiffness, settings.critical_damping)
        self.gain = error_rate_gain(settings.error_rate_cutoff_hz, rate_hz)
        self.limit = float(settings.torque_limit if torque_limit is None else torque_limit)
        self.previous: np.ndarray | None = None
        self.rate = np.zeros_like(self.stiffness)

    def step(self, angle: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Torque to hold until the next sample, and the dead-banded error ``Δq_n``."""
        error = dead_band(np.asarray(reference, dtype=float) - angle,
                          self.settings.dead_band_rad)
        previous = error if self.previous is None else self.previous
        self.rate = filtered_error_rate(error, previous, self.rate, self.dt, self.gain)
        self.previous = error
        torque = saturate(assistance_torque(self.stiffness, self.damping, error, self.rate),
                          self.limit)
        return torque, error
