"""One simulated trial, produced in consecutive blocks of samples.

Everything that does not depend on the closed loop — the gait phase, the intended
trajectory, the phase-dependent human stiffness, the per-stride variation — is computed
up front with vectorised numpy into float64 arrays; the compiled kernel
:func:`hilo_protocol.sim.loop.advance_legs` then runs the loop on them. All randomness of
a trial is drawn here, in a fixed order and in sizes that depend only on the participant
and the duration, from ``np.random.default_rng(seed)``: the same command on the same
state gives bit-identical samples, however the samples are blocked.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from hilo_protocol.controller import ControllerSettings, damping
from hilo_protocol.core_types import SampleBlock
from hilo_protocol.sim import loop
from hilo_protocol.sim.model import SimState, stance_weight, walk_update
from hilo_protocol.sim.participant import STRIDE_HARMONICS, Participant, fourier_basis
from hilo_protocol.sim.path_search import PathTables

_NB = 1 + 2 * STRIDE_HARMONICS


def _stride_noise_scale() -> np.ndarray:
    """Per-coefficient scale of ε (falling as 1/k) such that its RMS is 1 per joint."""
    scale = np.empty(_NB)
    scale[0] = 0.5
    for k in range(1, STRIDE_HARMONICS + 1):
        scale[2 * k - 1 : 2 * k + 1] = 1.0 / k
    return scale / math.sqrt(scale[0] ** 2 + 0.5 * np.sum(scale[1:] ** 2))


_EPS_SCALE = _stride_noise_scale()


def bus_steps(options: Mapping[str, Any]) -> tuple[float, float]:
    """The (angle [rad], torque [N·m]) steps of a device profile's ``options``.

    The sim driver's ``angle_resolution_rad`` and ``torque_resolution_nm`` (absent: 0,
    exact), as :class:`TrialSimulation` takes them: the driver's trials and the truth of
    a participant (:mod:`~hilo_protocol.sim.truth`) read them here alike.
    """
    return (float(options.get("angle_resolution_rad", 0.0)),
            float(options.get("torque_resolution_nm", 0.0)))


class TrialSimulation:
    """The simulation of one trial, produced block by block: the public plant API.

    Closed loop, :meth:`advance` runs the sampled-data controller of
    :mod:`hilo_protocol.controller` on the participant (the simulator). Open loop,
    :meth:`step` / :meth:`apply` hold a torque given by the caller over the next
    sample(s) — the CAN simulated firmware applies the torque the host sent — with the
    same participant arithmetic. :attr:`pose` is the pose of the next sample.

    The outcome is a pure function of the participant, the path, the controller, the
    command (stiffness, assistance, duration, seed), the torque ramp and ``state``.
    :attr:`final_state` is the participant's state after the trial, set once every
    sample is produced; :meth:`finish` gives it for a walk cut short too.
    """

    def __init__(self, participant: Participant, tables: PathTables,
                 controller: ControllerSettings | None, torque_limit: float, rate_hz: float,
                 trained_index: int, stiffness: np.ndarray, assisted: bool,
                 duration_s: float, seed: int, state: SimState, *, ramp_s: float = 0.0,
                 angle_resolution: float = 0.0, torque_resolution: float = 0.0,
                 jit: bool | None = None) -> None:
        """Prepare the trial; ``jit=False`` runs the pure-Python kernel (None: the
        default, compiled unless ``HILO_NO_JIT`` is set).

        ``controller`` None allows only the open loop (``stiffness`` is then what the
        participant feels the device to be); ``ramp_s`` is the safety envelope's torque
        ramp at the trial's start (closed loop). Closed loop, the controller sees the pose
        in steps of ``angle_resolution`` [rad] and the participant gets its torque in
        steps of ``torque_resolution`` [Nm] (0: exact; :func:`~hilo_protocol.sim.loop.
        device_constants`); the samples record the measured pose and the commanded torque.
        """
        p = participant
        self.jit = loop.jit_enabled() if jit is None else bool(jit)
        self.p = p
        self.tables = tables
        self.state = state.copy()
        self.rate = float(rate_hz)
        self.dt = 1.0 / self.rate
        self.duration_s = float(duration_s)
        self.n = max(round(self.duration_s * self.rate), 0)
        self.trained = int(trained_index)
        self.final_state: SimState | None = None
        self.done = 0
        self.controller = controller
        k = np.clip(np.asarray(stiffness, dtype=float).reshape(2, 2), 0.0, None)
        self.stiffness = k if assisted else np.zeros((2, 2))
        critical = controller.critical_damping if controller is not None else 0.0
        self.damping = damping(self.stiffness, critical)
        self.limit = float(torque_limit)
        self.dead_band = float(controller.dead_band_rad) if controller is not None else 0.0
        cutoff = controller.error_rate_cutoff_hz if controller is not None else 0.0

        # -- all randomness of the trial, in a fixed order and fixed sizes ----------------
        rng = np.random.default_rng(seed)
        z_behaviour = float(rng.standard_normal())
        phase0 = float(rng.random())
        n_strides = math.ceil(self.duration_s / (0.8 * p.stride_time_s)) + 4
        xi = rng.standard_normal(n_strides)
        eps = rng.standard_normal((2, n_strides + 2, 2, _NB)) * _EPS_SCALE
        eps_t = np.ascontiguousarray(eps.reshape(2, n_strides + 2, 2 * _NB).transpose(0, 2, 1))

        rho, sd = p.behaviour_rho, p.behaviour_sd
        self.behaviour = rho * state.behaviour + math.sqrt(1.0 - rho * rho) * sd * z_behaviour

        # -- gait phase of samples 0 .. N (the last one is where the trial's last step ends)
        t = np.arange(0, self.n + 1) * self.dt
        periods = p.stride_time_s * np.maximum(1.0 + p.stride_cv * xi, 0.5)
        first = -phase0 * periods[0]
        starts = np.concatenate([[first], first + np.cumsum(periods)])
        i = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, n_strides - 1)
        cont = i + (t - starts[i]) / periods[i]  # continuous phase of the trained leg

        # -- deviation amplitude over time: learning, behaviour, fatigue within the trial --
        fatigue = 1.0 - (1.0 - state.fatigue) * np.exp(-t / (60.0 * p.fatigue_tau_walk_min))
        growth = 1.0 + p.fatigue_gain * fatigue
        amp = (1.0 - p.learnable * state.learned) * math.exp(self.behaviour) * growth
        sigma = math.radians(p.stride_sd_deg) * growth

        path = tables.path
        n = self.n
        self.drive = np.empty((2, 6, n + 1))
        bounds: list[np.ndarray] = []
        self.leg_state = np.empty((2, loop.STATE_SIZE))
        for leg in (0, 1):
            c_leg = cont + (0.0 if leg == self.trained else 0.5)
            stride = np.floor(c_leg).astype(int)
            phase = c_leg - stride
            if leg == self.trained:
                self.phase = phase[:n]
            w = phase * phase * (3.0 - 2.0 * phase)  # smoothstep blend between strides
            # coef[n] = eps[stride]·(1 − w) + eps[stride + 1]·w, computed coefficient-major
            # (long rows for numpy) and laid out (N, 2, B) C-contiguous for the einsum,
            # whose summation order depends on the layout
            e = eps_t[leg]
            coef = e[:, stride]
            coef *= 1.0 - w
            later = e[:, stride + 1]
            later *= w
            coef += later
            coef = np.ascontiguousarray(coef.T).reshape(-1, 2, _NB)
            basis = fourier_basis(phase, STRIDE_HARMONICS)  # the mismatch's too
            noise = np.einsum("nb,njb->nj", basis, coef)
            # the intention is base + g·deviation: guidance removes part of the mismatch,
            # not the per-stride variation. Joints first (rows hip, knee), so numpy's
            # loops run along the samples; the same arithmetic, element for element.
            d = self.drive[leg]
            np.add(path.at_phase_rows(phase), sigma * noise.T, out=d[0:2])  # intention
            np.multiply(amp, p.mismatch_rows(leg, phase, basis), out=d[2:4])  # mismatch
            sf = np.asarray(p.swing_factor, dtype=float).reshape(-1, 1)  # (joint, 1) or (1, 1)
            np.multiply(np.asarray(p.stiffness, dtype=float).reshape(-1, 1),
                        sf + (1.0 - sf) * stance_weight(phase), out=d[4:6])  # human stiffness
            bounds.append(np.nonzero(np.diff(stride) > 0)[0])  # the step into a new stride
            g = np.asarray(state.guidance[leg], dtype=float)
            q = d[0:2, 0] + g * d[2:4, 0]  # sample 0: on the intention, at its velocity
            # [q0, q1, w0, w1 (velocity − intended), Δq0, Δq1 (previous sample), Δq̇0,
            #  Δq̇1 (filtered), m_hip, m_knee, g_hip, g_knee, K_felt hip, knee, Σu² hip,
            #  knee, samples in the stride, stride-boundary index, intention at the current
            #  sample (2), ramp time elapsed, controller started, the tracker's last chunk]
            self.leg_state[leg] = [
                q[0], q[1], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                *state.cocontraction[leg], *state.guidance[leg], *state.felt_stiffness[leg],
                0.0, 0.0, 0.0, 0.0, q[0], q[1], 0.0, 0.0, 0.0,
            ]
        # stride boundaries of both legs, padded with a sample that never comes
        width = max(len(b) for b in bounds) + 1
        self.bounds = np.full((2, width), n + 1, dtype=np.int64)
        for leg, b in enumerate(bounds):
            self.bounds[leg, :len(b)] = b
        human = loop.human_constants(p, self.rate)
        self.consts = np.array([
            loop.device_constants((float(self.stiffness[leg, 0]), float(self.stiffness[leg, 1])),
                                  (float(self.damping[leg, 0]), float(self.damping[leg, 1])),
                                  self.limit, self.dead_band, cutoff, ramp_s, self.rate,
                                  angle_resolution, torque_resolution)
            + human for leg in (0, 1)], dtype=np.float64)
        self.ints = loop.path_ints(tables.tracker, closed_loop=True)
        self.ints_open = loop.path_ints(tables.tracker, closed_loop=False)
        self.out = np.empty((2, 8, n))  # every sample is written before it is read
        self._no_torque = np.zeros((2, 2, 0))
        self._lists: tuple[Any, ...] | None = None

    @property
    def pose(self) -> np.ndarray:
        """The pose (2 legs, 2 joints) [rad] of the next sample (the measured angles)."""
        return self.leg_state[:, 0:2].copy()

    def advance(self, count: int) -> SampleBlock:
        """Closed loop: simulate the next ``count`` samples (fewer at the end of the trial)."""
        if self.controller is None:
            raise ValueError("this trial has no controller: drive it open loop (apply)")
        n0, n1 = self._run(count, self.ints, self._no_torque)
        return self._block(n0, n1)

    def apply(self, torque: np.ndarray) -> SampleBlock:
        """Open loop: hold ``torque[k]`` (K, 2 legs, 2 joints) [Nm] after each of the next
        ``K`` samples (fewer at the end of the trial); those samples' angles and torques."""
        u = np.asarray(torque, dtype=np.float64).reshape(-1, 2, 2)
        count = min(u.shape[0], self.n - self.done)
        held = np.ascontiguousarray(u[:count].transpose(1, 2, 0))
        n0, n1 = self._run(count, self.ints_open, held)
        return self._block(n0, n1)

    def step(self, torque: np.ndarray) -> np.ndarray:
        """Open loop, one sample: hold ``torque`` (2, 2) [Nm] over the next period; the
        new pose. Past the trial's last sample the participant stands still."""
        if self.done < self.n:
            held = np.ascontiguousarray(np.asarray(torque, dtype=np.float64).reshape(2, 2, 1))
            self._run(1, self.ints_open, held)
        return self.pose

    def finish(self) -> SimState:
        """The participant's state after the samples walked so far (the whole trial:
        :attr:`final_state`)."""
        if self.done >= self.n and self.final_state is not None:
            return self.final_state
        return walk_update(self.state, self.p, self.done * self.dt, self.behaviour,
                           self.leg_state[:, 8:14].tolist())

    def _run(self, count: int, ints: np.ndarray, torque: np.ndarray) -> tuple[int, int]:
        n0 = self.done
        n1 = min(self.n, n0 + max(int(count), 0))
        if n1 > n0:
            if self.jit:
                loop.advance_legs(self.tables.arrays, self.tables.chunks, ints, self.consts,
                                  self.drive, self.bounds, self.leg_state, torque, self.out,
                                  n0, n1)
            else:
                self._advance_python(ints, torque, n0, n1)
        self.done = n1
        if n1 >= self.n and self.final_state is None:
            self.final_state = walk_update(self.state, self.p, self.duration_s,
                                           self.behaviour, self.leg_state[:, 8:14].tolist())
        return n0, n1

    def _advance_python(self, ints: np.ndarray, torque: np.ndarray, n0: int, n1: int) -> None:
        """The pure-Python kernel, on lists (CPython indexes them fastest)."""
        if self._lists is None:
            path, chunks = self.tables.as_lists()
            self._lists = (path, chunks, self.consts.tolist(), self.drive.tolist(),
                           self.bounds.tolist())
        path, chunks, consts, drive, bounds = self._lists
        state = self.leg_state.tolist()
        loop.advance_legs_python(path, chunks, ints.tolist(), consts, drive, bounds, state,
                                 torque.tolist(), self.out, n0, n1)
        self.leg_state[:] = state

    def run(self) -> SampleBlock:
        """Every remaining sample at once (closed loop)."""
        return self.advance(self.n - self.done)

    def _block(self, n0: int, n1: int) -> SampleBlock:
        n = n1 - n0
        # (leg, quantity, joint, sample) → (quantity, sample, leg, joint)
        data = self.out[:, :, n0:n1].reshape(2, 4, 2, n).transpose(1, 3, 0, 2)
        return SampleBlock(
            time_s=np.arange(n0, n1) / self.rate,
            angle=np.ascontiguousarray(data[0]),
            reference=np.ascontiguousarray(data[1]),
            tracking_error=np.ascontiguousarray(data[2]),
            torque=np.ascontiguousarray(data[3]),
            phase=self.phase[n0:n1].copy(),
        )
