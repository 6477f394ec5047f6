"""The simulated participant and exoskeleton: the model, and the state that evolves.

One trial (:mod:`hilo_protocol.sim.trial`, :mod:`hilo_protocol.sim.loop`), per leg and
joint, at the device rate ``dt = 1/rate_hz``:

* **Gait phase.** Stride durations ``T_i = T0·(1 + c_T·ξ_i)``, a random phase at the
  start; the untrained leg runs half a cycle out of phase.
* **Intention** ``q_h = Q(φ) + σ_eff·ε(φ) + g·A_eff·P(φ)``: the reference path ``Q``;
  per-stride variation ``ε`` (random coefficients per stride, blended smoothly between
  strides); the participant's personal deviation shape ``P`` (offset + 2 harmonics, RMS 1
  per joint, faded out around heel strike) of amplitude (per joint)
  ``A_eff = A·(1 − learnable·x)·(1 + g_F·F)·e^b`` — learning ``x`` shrinks it, fatigue
  ``F`` grows it (and ``σ_eff``), ``b`` is the trial's AR(1) behavioural state
  (concentration) — scaled by ``g`` (co-adaptation, below).
* **Human.** A spring–damper with inertia around the intention, with inverse-dynamics
  feed-forward of the intended motion (unassisted, the participant walks exactly their
  intention): ``I·(q̈ − q̈_h) = m·k_h(φ)·(1 + (Δ/Δ_s)²)·Δ − B_h·Δ̇ + u``, ``Δ = q_h − q``;
  ``k_h`` is lower in swing, ``m`` is co-contraction, and the stiffening ``(Δ/Δ_s)²`` keeps
  a saturated device from dragging the participant far from their intention.
* **Exoskeleton.** The one sampled-data path controller of every device
  (:mod:`hilo_protocol.controller`): at each sample, from the measured pose, reference
  point = closest point of the path (:mod:`hilo_protocol.path_tracker`), ``Δq`` = dead
  band of ``q_ref − q`` per joint, ``Δq̇`` = backward difference through a first-order
  low-pass at ``error_rate_cutoff_hz``, ``u = K·Δq + B·Δq̇``, ``B = c_cr·√K``, saturated
  at the torque limit and scaled by the safety envelope's start-of-trial ramp; the
  torque is held over the period (zero-order hold). A trial with ``assisted = False``
  applies no torque at all.
* **Integration.** Per sample, the human's own terms implicitly (backward Euler, the
  stiffening linearised at a predictor that moves as intended) with the device's torque
  held — what a torque-controlled joint does with the host's command. The recorded
  torque is the torque applied over the period after the sample.
* **Co-adaptation, once per stride of each leg and joint.** The felt stiffness follows
  the joint's stiffness over :data:`FELT_STIFFNESS_STRIDES` (0 when unassisted);
  ``g → 1 − g_max·(1 − exp(−K_felt/K_g))`` over ``guidance_strides``; co-contraction
  ``m → 1 + g_m·u_rms/10 Nm + d·max(0, K_felt − K_c)/K_c`` over a few strides, from the
  torque felt and against a device stiffer than the comfort limit ``K_c`` (the paper's
  reason for its stiffness term). ``g`` carries over from trial to trial and through
  breaks, so the cost of a stiffness depends on what came before.

Between trials (:class:`SimState`): two-state motor learning (Smith, Ghazizadeh &
Shadmehr 2006) per whole minute walked; fatigue ``dF/dt = (1 − F)/τ_walk`` while walking
(also within a trial) and ``−F/τ_rest`` at rest; co-contraction relaxes at rest; overnight
the fast learning state, fatigue and co-adaptation reset and 90 % of the slow state is
kept.

**Two human models** share these equations and differ in what the terms stand for and in
their parameter ranges (:data:`~hilo_protocol.sim.participant.MODELS`,
``participant.model``; docs/simulator.md):

* ``tracking`` (the default). The participant sees their pose and the reference path on
  the feedback screen and tries to track it (the paper's task). ``A·P`` is the residual
  of their own visual tracking (hip 5–8°, knee 7–10° RMS before learning), ``σ·ε`` their
  stride-to-stride variation (1–2°). The device pulls the pose towards the path against
  the participant's impedance: it removes error beyond the dead band at a cost of effort
  (mostly damping: with ``c_cr = 10`` the device's impedance at walking frequencies is
  ``|K + jω·10√K|`` ≈ 300–1000 Nm/rad), and the participant co-contracts against the
  torque they feel (gain 0.6–1, which flattens the landscape at high stiffness). A
  firm device is also a haptic cue that helps them find the path: ``g`` removes up to
  50–70 % of the residual, 63 % of that at ``K_g`` = 40–80 (hip) and 100–180 (knee)
  Nm/rad; above their comfort stiffness (hip 150–250, knee 250–350) they resist.
  Practice removes 60–80 % of the residual; concentration varies from trial to trial
  (AR(1), SD 0.12–0.2 in log-amplitude). The optimum is interior, usually with the knee
  above the hip and above ``K0`` — the knee's residual is larger and its cue needs a
  firmer device.
* ``guidance`` (the model of earlier releases). The participant cannot see the path; a
  mismatch of 4–8° RMS (both joints) and 0.3–0.9° stride variation; once the device
  feels stiff they yield and drop 70–85 % of the mismatch (``K_g`` 40–90 / 70–140); it
  was calibrated for Eq. 1 as printed (``cost.normalisation=as_printed``).

The calibration (the targets, the sentences of the paper they come from, the measured
values) is ``bench/bench_calibration.py`` and docs/simulator.md. The deviation fades out
around heel strike because the normative path's loading-response hairpin (radius 0.2° at
97 % of the cycle) captures the closest point of any participant whose knee extends
further — the paper adjusted its path to each subject there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from hilo_protocol.sim.participant import (
    LEARNING_FAST,
    LEARNING_SLOW,
    OVERNIGHT_RETENTION,
    Participant,
)
from hilo_protocol.sim.path_search import PathTables

__all__ = ["PathTables", "SimState", "overnight_update", "rest_update", "walk_update"]

#: Stance (high human stiffness) from 2 % before heel strike to 60 % of the cycle.
STANCE_START, STANCE_END = -0.02, 0.60
#: Felt torque scale of co-contraction (Nm).
COCONTRACTION_TORQUE = 10.0
#: Strides over which the participant's sense of the device's stiffness settles.
FELT_STIFFNESS_STRIDES = 3.0
#: Time constant (s) with which co-contraction relaxes towards neutral at rest (guidance
#: is kept through a break and reset overnight).
REST_RELAX_S = 120.0


def _pairs(value: float) -> list[list[float]]:
    return [[value, value], [value, value]]


@dataclass
class SimState:
    """Everything about the virtual participant that evolves (JSON-serialisable).

    Per (leg, joint): ``cocontraction`` ``m``, ``guidance`` ``g`` and ``felt_stiffness``.
    """

    day: int = 1
    learn_fast: float = 0.0
    learn_slow: float = 0.0
    fatigue: float = 0.0
    behaviour: float = 0.0
    cocontraction: list[list[float]] = field(default_factory=lambda: _pairs(1.0))
    guidance: list[list[float]] = field(default_factory=lambda: _pairs(1.0))
    felt_stiffness: list[list[float]] = field(default_factory=lambda: _pairs(0.0))
    walked_s: float = 0.0  # over the study
    walked_day_s: float = 0.0
    learn_carry_s: float = 0.0  # walking not yet counted into a whole learning minute
    trials: int = 0

    def to_dict(self) -> dict[str, Any]:
        """Plain floats, ints and lists."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}  # the lists are rebuilt
        for name in ("cocontraction", "guidance", "felt_stiffness"):
            d[name] = [[float(x) for x in leg] for leg in getattr(self, name)]
        for name in ("learn_fast", "learn_slow", "fatigue", "behaviour", "walked_s",
                     "walked_day_s", "learn_carry_s"):
            d[name] = float(d[name])
        d["day"] = int(d["day"])
        d["trials"] = int(d["trials"])
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SimState:
        """Inverse of :meth:`to_dict` (unknown keys are an error)."""
        d = dict(data)
        for name in ("cocontraction", "guidance", "felt_stiffness"):
            d[name] = [[float(x) for x in leg] for leg in d[name]]
        return cls(**d)

    def copy(self) -> SimState:
        """An independent copy."""
        return SimState.from_dict(self.to_dict())

    @property
    def learned(self) -> float:
        """``x = x_fast + x_slow``, the learned fraction of the learnable mismatch."""
        return self.learn_fast + self.learn_slow


def learn_minute(state: SimState) -> None:
    """One minute of practice: the two-state update, in place."""
    error = 1.0 - state.learn_fast - state.learn_slow
    state.learn_fast = LEARNING_FAST["retention"] * state.learn_fast + LEARNING_FAST["rate"] * error
    state.learn_slow = LEARNING_SLOW["retention"] * state.learn_slow + LEARNING_SLOW["rate"] * error


def walk_update(state: SimState, p: Participant, duration_s: float, behaviour: float,
                legs: list[list[float]]) -> SimState:
    """The state after a trial of ``duration_s``.

    ``legs[leg]`` is that leg's ``[m_hip, m_knee, g_hip, g_knee, K_felt_hip, K_felt_knee]``
    at the end of the trial.
    """
    s = state.copy()
    s.fatigue = 1.0 - (1.0 - s.fatigue) * math.exp(-duration_s / (60.0 * p.fatigue_tau_walk_min))
    carry = s.learn_carry_s + duration_s
    while carry >= 60.0 - 1e-9:
        carry -= 60.0
        learn_minute(s)
    s.learn_carry_s = max(carry, 0.0)
    s.walked_s += duration_s
    s.walked_day_s += duration_s
    s.behaviour = float(behaviour)
    s.cocontraction = [[float(v) for v in leg[0:2]] for leg in legs]
    s.guidance = [[float(v) for v in leg[2:4]] for leg in legs]
    s.felt_stiffness = [[float(v) for v in leg[4:6]] for leg in legs]
    s.trials += 1
    return s


def rest_update(state: SimState, p: Participant, duration_s: float) -> SimState:
    """The state after resting ``duration_s``: fatigue recovers, co-contraction relaxes."""
    s = state.copy()
    duration_s = max(float(duration_s), 0.0)
    s.fatigue *= math.exp(-duration_s / (60.0 * p.fatigue_tau_rest_min))
    keep = math.exp(-duration_s / REST_RELAX_S)
    s.cocontraction = [[1.0 + (m - 1.0) * keep for m in leg] for leg in s.cocontraction]
    return s


def overnight_update(state: SimState, nights: int = 1) -> SimState:
    """The next day's state: fast learning reset, slow mostly kept, rested and neutral."""
    s = state.copy()
    s.learn_fast = 0.0
    s.learn_slow *= OVERNIGHT_RETENTION ** max(nights, 0)
    s.fatigue = 0.0
    s.behaviour = 0.0
    s.cocontraction = _pairs(1.0)
    s.guidance = _pairs(1.0)
    s.felt_stiffness = _pairs(0.0)
    s.walked_day_s = 0.0
    s.learn_carry_s = 0.0
    s.day += max(nights, 0)
    return s


def stance_weight(phase: np.ndarray) -> np.ndarray:
    """Smooth periodic window: ≈1 in stance, ≈0 in swing."""
    centre = 0.5 * (STANCE_START + STANCE_END)
    half = 0.5 * (STANCE_END - STANCE_START)
    x = np.cos(2.0 * np.pi * (phase - centre)) - math.cos(2.0 * np.pi * half)
    return 0.5 + 0.5 * np.tanh(12.0 * x)
