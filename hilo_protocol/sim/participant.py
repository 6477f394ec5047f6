"""The virtual participant: fixed parameters drawn deterministically from an integer seed.

A human model (``participant.model``) is a set of parameter ranges,
:data:`MODELS`: ``tracking`` (:data:`TRACKING_RANGES`, the default) and ``guidance``
(:data:`GUIDANCE_RANGES`, the model of earlier releases); :mod:`hilo_protocol.sim.model`
describes both. Every scalar is drawn uniformly from its range (pairs are hip, knee; a
parameter in :data:`PER_JOINT` given one range takes one draw for both joints), in the
order of :data:`GUIDANCE_RANGES`, then the deviation shapes, all from
``np.random.default_rng([seed, 0x5EED])``: the same seed and model is the same person on
every machine and in every process.

Units: radians, Nm/rad, Nm·s/rad, kg·m², seconds, unless a name says otherwise.

Calibration of ``tracking`` (``bench/bench_calibration.py``; the paper's controller and
weights, ``cost.normalisation=squared``, 1° dead band; docs/simulator.md has the measured
targets):

* ``mismatch_deg`` hip 5–8°, knee 7–10° RMS and ``stride_sd_deg`` 1–2°: the residual and
  the stride-to-stride variation of a first-time user tracking the path on the screen;
  with the haptic cue ``guidance_max`` 0.5–0.7 they make the stiffness term a median 13 %
  of the cost at ``K0`` and 15 % at the optimum (the paper's "approximately 10 %").
* ``guidance_stiffness`` hip 40–80, knee 100–180 Nm/rad and ``comfort_stiffness`` hip
  150–250, knee 250–350 Nm/rad: the interior optimum with the knee above the hip and
  ``K0`` for most participants.
* ``cocontraction_gain`` 0.6–1: the participant stiffens against the torque they feel,
  which flattens the landscape, so that a six-participant study often does not tell the
  controllers apart (10 of 20 simulated studies: a significant day effect only).
* ``learnable`` 0.6–0.8 (two-state learning per minute, :data:`LEARNING_FAST`,
  :data:`LEARNING_SLOW`, 90 % of the slow state kept overnight): familiarisation and
  validation costs fall from day 1 to day 2 for nearly every participant.
* ``behaviour_sd`` 0.12–0.2 (AR(1), ``behaviour_rho`` 0.5–0.8) with the stride noise: a
  trial-to-trial cost CV of roughly 10–25 %.
* The rest as in ``guidance``: stride time 1.1–1.5 s; inertia of limb + link + reflected
  actuator hip 0.9–1.5, knee 0.25–0.5 kg·m²; human stiffness 60–150 / 60–110 Nm/rad in
  stance, lower in swing; fatigue ``τ_walk`` 1–3 h, ``τ_rest`` 5–20 min, gain 0.4–1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Harmonics of the participant's mismatch shape P(φ) (plus an offset), and their scale.
MISMATCH_HARMONICS = 2
MISMATCH_SPECTRUM = (0.7, 1.0, 0.4)
#: Harmonics of the per-stride variation ε(φ) (plus an offset).
STRIDE_HARMONICS = 2
#: The mismatch fades out from terminal swing to the end of loading response, where the
#: lab adjusts the path to the participant (paper, Sec. IV-C) — and where the normative
#: path's loading-response hairpin would otherwise trap the closest point.
HEEL_STRIKE_TAPER = ((0.84, 0.94), (0.10, 0.20))  # (fade-out start, end), (fade-in start, end)

#: Parameters that are (hip, knee) pairs even where a model gives them one range.
PER_JOINT = ("mismatch_deg",)

Ranges = dict[str, tuple[float, float] | tuple[tuple[float, float], tuple[float, float]]]

#: The ``guidance`` model's (low, high) of each parameter; pairs are (hip, knee).
GUIDANCE_RANGES: Ranges = {
    "stride_time_s": (1.1, 1.5),
    "stride_cv": (0.01, 0.03),
    # limb + exoskeleton link + reflected actuator inertia
    "inertia": ((0.9, 1.5), (0.25, 0.5)),
    # the human's stiffness around their intention in stance; swing multiplies it
    "stiffness": ((60.0, 150.0), (60.0, 110.0)),
    "swing_factor": ((0.5, 0.8), (0.3, 0.6)),
    "damping": ((2.0, 6.0), (0.5, 2.0)),
    # stiffness × (1 + (deviation / this)²): large pushes are resisted (no capture)
    "stiffening_deg": (6.0, 10.0),
    "mismatch_deg": (4.0, 8.0),  # RMS of A·P(φ) per joint (before the heel-strike taper)
    "stride_sd_deg": (0.3, 0.9),
    # co-adaptation, per stride, from the RMS torque felt at each joint
    "cocontraction_gain": (0.2, 0.5),  # m → 1 + gain · u_rms / 10 Nm
    "cocontraction_strides": (3.0, 8.0),
    "guidance_max": (0.7, 0.85),  # fraction of their deviation a guided participant drops
    "guidance_stiffness": ((40.0, 90.0), (70.0, 140.0)),  # felt Nm/rad for half of that
    "guidance_strides": (5.0, 15.0),
    # stiffness above which the device becomes uncomfortable and the participant resists
    "comfort_stiffness": ((100.0, 200.0), (200.0, 300.0)),
    "discomfort_gain": (1.0, 2.0),  # m → m + gain · (K_felt − K_c)/K_c above it
    # motor learning (two-state, per minute walked)
    "learnable": (0.3, 0.5),  # fraction of the mismatch that practice can remove
    # fatigue: rises while walking, recovers at rest
    "fatigue_tau_walk_min": (60.0, 180.0),
    "fatigue_tau_rest_min": (5.0, 20.0),
    "fatigue_gain": (0.4, 1.0),  # mismatch and variability × (1 + gain · F)
    # behaviour between trials: AR(1) in log-amplitude of the mismatch
    "behaviour_rho": (0.5, 0.8),
    "behaviour_sd": (0.02, 0.05),
}

#: The ``tracking`` model's ranges (the default; see the module docstring).
TRACKING_RANGES: Ranges = {
    **GUIDANCE_RANGES,
    # the residual of the participant's own visual tracking, RMS per joint (hip, knee)
    "mismatch_deg": ((5.0, 8.0), (7.0, 10.0)),
    # stride-to-stride variation of their gait (not guided: the device corrects it)
    "stride_sd_deg": (1.0, 2.0),
    # haptic cue: a firm device helps them find the path, removing up to this fraction of
    # the residual, 63 % of it at this felt stiffness (hip, knee)
    "guidance_max": (0.5, 0.7),
    "guidance_stiffness": ((40.0, 80.0), (100.0, 180.0)),
    # co-contraction against the torque they feel: m → 1 + gain · u_rms / 10 Nm
    "cocontraction_gain": (0.6, 1.0),
    # comfort: above this stiffness the participant co-contracts against the device
    "comfort_stiffness": ((150.0, 250.0), (250.0, 350.0)),
    "discomfort_gain": (1.0, 2.0),
    # motor learning: the fraction of the residual that practice removes
    "learnable": (0.6, 0.8),
    # concentration: the trial's behavioural state (AR(1) in log-amplitude of the residual)
    "behaviour_sd": (0.12, 0.2),
}

#: The human models, by the name ``participant.model`` selects.
MODELS: dict[str, Ranges] = {"tracking": TRACKING_RANGES, "guidance": GUIDANCE_RANGES}
#: The model of ``participant.model``'s default.
DEFAULT_MODEL = "tracking"
#: The default model's ranges.
RANGES = MODELS[DEFAULT_MODEL]

#: Two-state learning per minute walked (Smith, Ghazizadeh & Shadmehr 2006):
#: ``x ← retention·x + rate·(1 − x_fast − x_slow)``.
LEARNING_FAST = {"retention": 0.90, "rate": 0.06}
LEARNING_SLOW = {"retention": 0.999, "rate": 0.012}
#: Fraction of the slow learning state kept overnight (the fast state resets).
OVERNIGHT_RETENTION = 0.9


@dataclass(frozen=True)
class Participant:
    """Fixed parameters of one virtual participant (see :data:`RANGES`)."""

    seed: int
    model: str
    stride_time_s: float
    stride_cv: float
    inertia: tuple[float, float]
    stiffness: tuple[float, float]
    swing_factor: tuple[float, float]
    damping: tuple[float, float]
    stiffening_deg: float
    mismatch_deg: tuple[float, float]
    stride_sd_deg: float
    cocontraction_gain: float
    cocontraction_strides: float
    guidance_max: float
    guidance_stiffness: tuple[float, float]
    guidance_strides: float
    comfort_stiffness: tuple[float, float]
    discomfort_gain: float
    learnable: float
    fatigue_tau_walk_min: float
    fatigue_tau_rest_min: float
    fatigue_gain: float
    behaviour_rho: float
    behaviour_sd: float
    #: (2 legs, 2 joints, 1 + 2·MISMATCH_HARMONICS) Fourier coefficients of P(φ),
    #: ``[offset, cos 2πφ, sin 2πφ, cos 4πφ, sin 4πφ]``, RMS 1 per joint.
    mismatch_shape: np.ndarray

    def mismatch(self, leg: int, phase: np.ndarray, basis: np.ndarray | None = None
                 ) -> np.ndarray:
        """``A·P(φ)`` of one leg, (len(phase), 2) radians, before learning and fatigue.

        ``basis``: ``fourier_basis(phase, MISMATCH_HARMONICS)`` if the caller has it
        (the trial's per-stride variation has as many harmonics); else computed here.
        """
        return self.mismatch_rows(leg, phase, basis).T

    def mismatch_rows(self, leg: int, phase: np.ndarray, basis: np.ndarray | None = None
                      ) -> np.ndarray:
        """:meth:`mismatch` with the joints first: (2, len(phase)), rows hip and knee."""
        phase = np.asarray(phase, dtype=float)
        if basis is None or basis.shape != (len(phase), 1 + 2 * MISMATCH_HARMONICS):
            basis = fourier_basis(phase, MISMATCH_HARMONICS)
        shape = np.einsum("nb,jb->nj", basis, self.mismatch_shape[leg])  # no BLAS
        amplitude = np.radians(np.asarray(self.mismatch_deg, dtype=float))
        out: np.ndarray = (amplitude.reshape(-1, 1) * heel_strike_taper(phase)) * shape.T
        return out


def heel_strike_taper(phase: np.ndarray) -> np.ndarray:
    """1 from loading response to terminal swing, fading to 0 around heel strike."""
    (a, b), (c, d) = HEEL_STRIKE_TAPER
    phase = np.mod(np.asarray(phase, dtype=float), 1.0)
    out = _smoothstep((phase - c) / (d - c)) * (1.0 - _smoothstep((phase - a) / (b - a)))
    return out


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def fourier_basis(phase: np.ndarray, harmonics: int) -> np.ndarray:
    """(N, 1 + 2·harmonics) columns ``[1, cos 2πφ, sin 2πφ, cos 4πφ, ...]``."""
    k = np.arange(1, harmonics + 1)
    angle = 2.0 * np.pi * np.multiply.outer(phase, k)
    out = np.empty((*np.shape(phase), 1 + 2 * harmonics))
    out[..., 0] = 1.0
    out[..., 1::2] = np.cos(angle)
    out[..., 2::2] = np.sin(angle)
    return out


def _shape(rng: np.random.Generator) -> np.ndarray:
    """Random mismatch coefficients with :data:`MISMATCH_SPECTRUM`, RMS 1 per joint."""
    scale = np.empty(1 + 2 * MISMATCH_HARMONICS)
    scale[0] = MISMATCH_SPECTRUM[0]
    for k in range(1, MISMATCH_HARMONICS + 1):
        scale[2 * k - 1 : 2 * k + 1] = MISMATCH_SPECTRUM[k]
    coef = rng.standard_normal((2, 2, scale.size)) * scale
    # RMS over a cycle of a0 + Σ a cos + b sin is sqrt(a0² + Σ (a² + b²)/2)
    rms = np.sqrt(coef[..., 0] ** 2 + 0.5 * np.sum(coef[..., 1:] ** 2, axis=-1))
    return coef / rms[..., None]


def draw_participant(seed: int, model: str = DEFAULT_MODEL) -> Participant:
    """The participant of ``seed`` under ``model``: every range of that model's
    :data:`MODELS` entry sampled uniformly, in the order of :data:`GUIDANCE_RANGES`."""
    if model not in MODELS:
        raise ValueError(f"unknown human model {model!r} (known: {', '.join(MODELS)})")
    ranges = MODELS[model]
    rng = np.random.default_rng([int(seed), 0x5EED])
    values: dict[str, object] = {}
    for name in GUIDANCE_RANGES:
        bounds = ranges[name]
        if isinstance(bounds[0], tuple):
            values[name] = tuple(float(rng.uniform(lo, hi)) for lo, hi in bounds)  # type: ignore[misc]
        else:
            lo, hi = bounds  # type: ignore[misc]
            values[name] = float(rng.uniform(lo, hi))
            if name in PER_JOINT:  # one draw, the same for both joints
                values[name] = (values[name], values[name])
    shape = _shape(rng)
    shape.setflags(write=False)
    return Participant(seed=int(seed), model=model, mismatch_shape=shape, **values)  # type: ignore[arg-type]
