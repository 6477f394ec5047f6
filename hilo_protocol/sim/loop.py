"""The closed loop of both legs, one sample at a time: a numba-compiled kernel.

The model is described in :mod:`hilo_protocol.sim.model`. Each sample ``n`` is what a
sampled-data device does, in this order:

1. **measure** the pose ``q_n`` (in the device's resolution, if it has one: a bus carries
   angles in steps, e.g. the ``exo_h3`` profile's 10⁻⁴ rad);
2. **the controller** (:mod:`hilo_protocol.controller`, inlined): ``q_ref,n`` = the closest
   point of the path (:mod:`hilo_protocol.path_tracker`, inlined), ``Δq_n`` = dead band,
   filtered backward difference, ``u_n = sat(K·Δq_n + B·Δq̇_n)``, times the safety
   envelope's start-of-trial torque ramp — or, *open loop*, ``u_n`` given by the caller
   (the CAN firmware applies the torque the host sent); the participant gets ``u_n`` in
   the device's torque resolution, if it has one (the samples record ``u_n`` as commanded);
3. **the participant** (the block marked "the participant" below: the only human terms
   of the kernel): one step of ``I·(q̈ − q̈_h) = m·k_h(φ)·(1 + (Δ/Δ_s)²)·Δ − B_h·Δ̇ + u``
   with ``u_n`` held over the period and the human's own terms implicit (backward Euler,
   the stiffening linearised at the predictor), giving ``q_{n+1}``;
4. once per stride, the participant's co-adaptation.

Everything that does not depend on the loop is precomputed by
:class:`~hilo_protocol.sim.trial.TrialSimulation` (the drive arrays) and by
:func:`device_constants` / :func:`human_constants`; :func:`advance_legs_python` then runs
samples ``n0 .. n1-1`` of both legs on plain arrays. It is written in the subset of
Python that numba compiles and is compiled with ``numba.njit(cache=True)`` (no
``fastmath``: every operation is the IEEE-754 one CPython performs, in the same order, so
the compiled kernel and the pure-Python function give the same samples bit for bit;
``tests/test_sim_kernel.py``; and the inlined tracker and controller give the same bits
as the shared functions, ``tests/test_one_model.py``).

The compiled kernel is, in this order of preference: the module the install compiled
ahead of time (:mod:`~hilo_protocol.sim.kernel_aot`, built by
:mod:`~hilo_protocol.sim.kernel_build`; numba is then never imported), or numba's
just-in-time compilation on first use (numba is imported then, not at import time),
cached on disk next to this file, or in numba's user-wide cache when the package folder
is read-only, or not at all when neither is writable. ``HILO_NO_AOT=1`` in the
environment skips the prebuilt module; ``HILO_NO_JIT=1`` (or numba missing, and no
prebuilt module) runs :func:`advance_legs_python` instead: the same arithmetic, much
slower.

Array layout of one trial (``n`` samples; ``leg`` first wherever there is one):

* ``path`` (5, M): vertices ``px, py``, segments ``sx, sy``, ``1/|segment|²``;
  ``chunks`` (3, C): the tracker's bounding circles ``cx, cy, radius``
  (:class:`~hilo_protocol.path_tracker.PathTracker`); ``ints`` = ``[M, C, segments per
  chunk, closed loop (1) or open loop (0)]`` (int64).
* ``consts`` (2, :data:`N_CONSTS`) float64: :func:`device_constants` then
  :func:`human_constants` of each leg.
* ``drive`` (2, 6, n + 1): intention ``qe0, qe1``, mismatch ``mm0, mm1``, human stiffness
  ``kh0, kh1`` at samples ``0 .. n``; ``bounds`` (2, B) int64: the samples after which a
  stride ends, then at least one value ≥ n (never reached).
* ``state`` (2, :data:`STATE_SIZE`) float64, updated in place (layout in
  :class:`~hilo_protocol.sim.trial.TrialSimulation`).
* ``torque`` (2, 2, n1 − n0) float64: open loop, the torque held after sample ``n0 + k``
  (leg, joint, k); ignored in closed loop.
* ``out`` (2, 8, n) float64, written for samples ``n0 .. n1-1``: angle, reference,
  tracking error and torque, (hip, knee) each (open loop: reference and error 0).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hilo_protocol.controller import error_rate_gain
from hilo_protocol.path_tracker import CHUNK_SEGMENTS, PathTracker
from hilo_protocol.sim.model import COCONTRACTION_TORQUE, FELT_STIFFNESS_STRIDES
from hilo_protocol.sim.participant import Participant

log = logging.getLogger(__name__)

#: Length of a leg's state vector.
STATE_SIZE = 23
#: Lengths of a leg's device and human constants (:func:`device_constants`,
#: :func:`human_constants`) and of the whole vector.
N_DEVICE_CONSTS = 10
N_HUMAN_CONSTS = 18
N_CONSTS = N_DEVICE_CONSTS + N_HUMAN_CONSTS
#: Set (to anything but ``""`` or ``"0"``) to run the pure-Python kernel.
NO_JIT_ENV = "HILO_NO_JIT"
#: Set (to anything but ``""`` or ``"0"``) to compile the kernel just in time even where
#: the install built it ahead of time.
NO_AOT_ENV = "HILO_NO_AOT"


def device_constants(stiffness: tuple[float, float], damping: tuple[float, float],
                     torque_limit: float, dead_band: float, cutoff_hz: float,
                     ramp_s: float, rate: float, angle_resolution: float = 0.0,
                     torque_resolution: float = 0.0) -> list[float]:
    """The controller's constants for one leg (:data:`N_DEVICE_CONSTS` floats).

    ``stiffness`` and ``damping`` are the leg's (hip, knee) gains applied (0 when
    unassisted; also what the participant feels), ``ramp_s`` the envelope's torque ramp at
    the trial's start (0: none), ``rate`` the sample rate in Hz. ``angle_resolution``
    [rad] and ``torque_resolution`` [Nm] are the steps in which the device measures the
    pose and applies the torque (0: exact), as a bus carries them: the value rounded to a
    whole number of steps, half to even, then times the step (a DBC signal's
    ``round(x / scale) * scale``).
    """
    return [float(stiffness[0]), float(stiffness[1]), float(damping[0]), float(damping[1]),
            float(torque_limit), float(dead_band), error_rate_gain(cutoff_hz, rate),
            float(ramp_s), float(angle_resolution), float(torque_resolution)]


def human_constants(p: Participant, rate: float) -> list[float]:
    """The participant's constants for one leg (:data:`N_HUMAN_CONSTS` floats)."""
    bhw0, bhw1 = p.damping
    kc0, kc1 = p.comfort_stiffness
    gtor0, gtor1 = p.guidance_stiffness
    return [
        1.0 / rate, rate, bhw0, bhw1,
        # I/dt² + B_h/dt: the inertial and damping resistance to a pose change in one step
        p.inertia[0] * rate * rate + bhw0 * rate,
        p.inertia[1] * rate * rate + bhw1 * rate,
        1.0 / math.radians(p.stiffening_deg) ** 2,
        p.cocontraction_gain / COCONTRACTION_TORQUE,
        1.0 - math.exp(-1.0 / p.cocontraction_strides),
        p.guidance_max, gtor0, gtor1, kc0, kc1,
        p.discomfort_gain / kc0, p.discomfort_gain / kc1,
        1.0 - math.exp(-1.0 / p.guidance_strides),
        1.0 - math.exp(-1.0 / FELT_STIFFNESS_STRIDES),
    ]


def path_ints(tracker: PathTracker, closed_loop: bool = True) -> np.ndarray:
    """``[M, chunks, segments per chunk, closed loop]`` (int64)."""
    return np.array([tracker.size, tracker.chunks.shape[1], CHUNK_SEGMENTS,
                     1 if closed_loop else 0], dtype=np.int64)


def advance_legs_python(path: Any, chunks: Any, ints: Any, consts: Any, drive: Any,
                        bounds: Any, state: Any, torque: Any, out: Any, n0: int,
                        n1: int) -> None:
    """Simulate samples ``n0 .. n1-1`` of both legs, in place (layout: module docstring).

    The pure-Python reference of the compiled kernel (:func:`advance_legs`); any
    indexable sequences do (lists run it fastest in CPython).
    """
    px = path[0]
    py = path[1]
    sx = path[2]
    sy = path[3]
    inv = path[4]
    cx = chunks[0]
    cy = chunks[1]
    cr = chunks[2]
    size = ints[0]
    nch = ints[1]
    cs = ints[2]
    closed = ints[3] != 0
    sqrt = math.sqrt
    exp = math.exp
    inf = math.inf
    for leg in range(2):
        c = consts[leg]
        # the device (controller) ...
        k0 = c[0]
        k1 = c[1]
        b0 = c[2]
        b1 = c[3]
        lim = c[4]
        rdb = c[5]
        alpha = c[6]
        ramp_s = c[7]
        ares = c[8]
        tres = c[9]
        # ... and the participant
        dt = c[10]
        rate = c[11]
        bhw0 = c[12]
        bhw1 = c[13]
        ia0 = c[14]
        ia1 = c[15]
        ist2 = c[16]
        gm = c[17]
        am = c[18]
        gmax = c[19]
        gtor0 = c[20]
        gtor1 = c[21]
        kc0 = c[22]
        kc1 = c[23]
        ic0 = c[24]
        ic1 = c[25]
        ag = c[26]
        af = c[27]
        d = drive[leg]
        qe0s = d[0]
        qe1s = d[1]
        mm0s = d[2]
        mm1s = d[3]
        kh0s = d[4]
        kh1s = d[5]
        lb = bounds[leg]
        o = out[leg]
        o_q0 = o[0]
        o_q1 = o[1]
        o_r0 = o[2]
        o_r1 = o[3]
        o_d0 = o[4]
        o_d1 = o[5]
        o_u0 = o[6]
        o_u1 = o[7]
        tin = torque[leg]
        tin0 = tin[0]
        tin1 = tin[1]
        st = state[leg]
        q0 = st[0]
        q1 = st[1]
        w0 = st[2]
        w1 = st[3]
        pd0 = st[4]
        pd1 = st[5]
        fr0 = st[6]
        fr1 = st[7]
        mh = st[8]
        mk = st[9]
        gh = st[10]
        gk = st[11]
        fh = st[12]
        fk = st[13]
        sh = st[14]
        sk = st[15]
        cnt = st[16]
        bi = int(st[17])
        qp0 = st[18]
        qp1 = st[19]
        elapsed = st[20]
        started = st[21] != 0.0
        pc = int(st[22])
        nb = lb[bi]
        for n in range(n0, n1):
            if closed:
                # -- the measurement: the pose in the device's resolution ----------------
                if ares > 0.0:
                    m0 = round(q0 / ares) * ares
                    m1 = round(q1 / ares) * ares
                else:
                    m0 = q0
                    m1 = q1
                # -- the tracker: closest point of the path (hilo_protocol.path_tracker) --
                # the previous sample's chunk first (only the order of the search: the
                # answer is the same), then every chunk whose bounding circle is not
                # farther than the best distance so far; ties: lowest segment
                bc = pc
                best = inf
                bh = 0
                r0 = 0.0
                r1 = 0.0
                sb = inf
                for k in range(nch + 1):
                    if k == 0:
                        ch = bc
                    else:
                        ch = k - 1
                        if ch == bc:
                            continue
                        ex = m0 - cx[ch]
                        ey = m1 - cy[ch]
                        lim2 = sb + cr[ch]
                        if ex * ex + ey * ey > lim2 * lim2:
                            continue
                    h1 = ch * cs + cs
                    if h1 > size:
                        h1 = size
                    for h in range(ch * cs, h1):
                        t = ((m0 - px[h]) * sx[h] + (m1 - py[h]) * sy[h]) * inv[h]
                        if t < 0.0:
                            t = 0.0
                        elif t > 1.0:
                            t = 1.0
                        rx = px[h] + t * sx[h]
                        ry = py[h] + t * sy[h]
                        ex = m0 - rx
                        ey = m1 - ry
                        dj = ex * ex + ey * ey
                        if dj < best or (dj == best and h < bh):
                            best = dj
                            bh = h
                            r0 = rx
                            r1 = ry
                    sb = sqrt(best)
                pc = bh // cs
                # -- the controller (hilo_protocol.controller) --------------------------
                e = r0 - m0
                if e > rdb:
                    d0 = e - rdb
                elif e < -rdb:
                    d0 = e + rdb
                else:
                    d0 = 0.0
                e = r1 - m1
                if e > rdb:
                    d1 = e - rdb
                elif e < -rdb:
                    d1 = e + rdb
                else:
                    d1 = 0.0
                if not started:
                    pd0 = d0
                    pd1 = d1
                    started = True
                fr0 = fr0 + alpha * ((d0 - pd0) / dt - fr0)
                fr1 = fr1 + alpha * ((d1 - pd1) / dt - fr1)
                pd0 = d0
                pd1 = d1
                u0 = k0 * d0 + b0 * fr0
                if u0 > lim:
                    u0 = lim
                elif u0 < -lim:
                    u0 = -lim
                u1 = k1 * d1 + b1 * fr1
                if u1 > lim:
                    u1 = lim
                elif u1 < -lim:
                    u1 = -lim
                # the safety envelope's ramp at the trial's start (DeviceDriver.limit_torque)
                scale = 1.0
                if ramp_s > 0.0:
                    scale = elapsed / ramp_s
                    if scale > 1.0:
                        scale = 1.0
                elapsed += dt
                u0 = u0 * scale
                u1 = u1 * scale
                o_q0[n] = m0
                o_q1[n] = m1
                o_u0[n] = u0
                o_u1[n] = u1
                # the torque applied: the command in the device's resolution
                if tres > 0.0:
                    u0 = round(u0 / tres) * tres
                    u1 = round(u1 / tres) * tres
            else:
                # open loop: the torque the caller applies
                r0 = 0.0
                r1 = 0.0
                d0 = 0.0
                d1 = 0.0
                u0 = tin0[n - n0]
                u1 = tin1[n - n0]
                o_q0[n] = q0
                o_q1[n] = q1
                o_u0[n] = u0
                o_u1[n] = u1
            o_r0[n] = r0
            o_r1[n] = r1
            o_d0[n] = d0
            o_d1[n] = d1
            # -- the participant: one period with u held -----------------------------------
            # the intention at the next sample (guided part of the mismatch removed);
            # predictor: the pose moves as intended plus the last velocity deviation
            i0 = qe0s[n + 1] + gh * mm0s[n + 1]
            i1 = qe1s[n + 1] + gk * mm1s[n + 1]
            s0 = q0 + (i0 - qp0) + dt * w0
            s1 = q1 + (i1 - qp1) + dt * w1
            qp0 = i0
            qp1 = i1
            # stiffness (co-contraction, stiffening at the predictor), inertia and damping
            # implicit; the step solves (I/dt² + B_h/dt + k)·x = k·Δ − B_h·w + u for the
            # pose change x beyond the predictor
            h0 = i0 - s0
            h1 = i1 - s1
            ke0 = kh0s[n + 1] * mh * (1.0 + h0 * h0 * ist2)
            ke1 = kh1s[n + 1] * mk * (1.0 + h1 * h1 * ist2)
            x0 = (ke0 * h0 - bhw0 * w0 + u0) / (ke0 + ia0)
            x1 = (ke1 * h1 - bhw1 * w1 + u1) / (ke1 + ia1)
            q0 = s0 + x0
            q1 = s1 + x1
            w0 += x0 * rate
            w1 += x1 * rate
            # co-adaptation once per stride
            sh += u0 * u0
            sk += u1 * u1
            cnt += 1.0
            if n == nb:
                # co-contraction: from the felt torque, and against a device stiffer than
                # is comfortable
                x = fh - kc0
                mh += (1.0 + gm * sqrt(sh / cnt) + (x * ic0 if x > 0.0 else 0.0) - mh) * am
                x = fk - kc1
                mk += (1.0 + gm * sqrt(sk / cnt) + (x * ic1 if x > 0.0 else 0.0) - mk) * am
                fh += (k0 - fh) * af
                fk += (k1 - fk) * af
                gh += (1.0 - gmax * (1.0 - exp(-fh / gtor0)) - gh) * ag
                gk += (1.0 - gmax * (1.0 - exp(-fk / gtor1)) - gk) * ag
                sh = 0.0
                sk = 0.0
                cnt = 0.0
                bi += 1
                nb = lb[bi]
        st[0] = q0
        st[1] = q1
        st[2] = w0
        st[3] = w1
        st[4] = pd0
        st[5] = pd1
        st[6] = fr0
        st[7] = fr1
        st[8] = mh
        st[9] = mk
        st[10] = gh
        st[11] = gk
        st[12] = fh
        st[13] = fk
        st[14] = sh
        st[15] = sk
        st[16] = cnt
        st[17] = float(bi)
        st[18] = qp0
        st[19] = qp1
        st[20] = elapsed
        st[21] = 1.0 if started else 0.0
        st[22] = float(pc)


Kernel = Callable[..., None]

_lock = threading.Lock()
_compiled: Kernel | None = None
#: Which compiled kernel :func:`compiled_kernel` found: ``"aot"`` (the install's prebuilt
#: module), ``"jit"`` (numba, just in time) or None (not yet asked, or none: pure Python).
kernel_kind: str | None = None
#: Why the prebuilt module is not used ("" when it is; None: not yet looked for).
aot_unavailable: str | None = None
#: Seconds the first call of the compiled kernel took to compile or load it (None: not
#: yet called) and whether numba found it in its on-disk cache (None for the prebuilt
#: module, which numba never sees).
compile_seconds: float | None = None
loaded_from_cache: bool | None = None


def jit_enabled() -> bool:
    """False when ``HILO_NO_JIT`` asks for the pure-Python kernel."""
    return os.environ.get(NO_JIT_ENV, "").strip() in ("", "0")


def _aot_enabled() -> bool:
    return os.environ.get(NO_AOT_ENV, "").strip() in ("", "0")


def compiled_kernel() -> Kernel | None:
    """The compiled :func:`advance_legs_python`: the install's prebuilt module if it
    matches this source and CPU, else numba's dispatcher (None if numba is missing).

    numba's compilation is cached on disk when a cache location is writable and compiled
    in memory otherwise; :data:`kernel_kind` says which kernel this is.
    """
    global _compiled, kernel_kind, aot_unavailable
    if _compiled is not None:
        return _compiled
    with _lock:
        if _compiled is None:
            if _aot_enabled():
                from hilo_protocol.sim import kernel_aot

                kernel, aot_unavailable = kernel_aot.load()
                if kernel is not None:
                    _compiled, kernel_kind = kernel, "aot"
                    return _compiled
            else:
                aot_unavailable = f"{NO_AOT_ENV} is set"
            try:
                import numba
            except ImportError as exc:  # a dependency, but keep the simulator usable
                log.warning("numba is not available (%s): the simulator runs in pure Python",
                            exc)
                return None
            try:
                _compiled = numba.njit(cache=True, nogil=True)(advance_legs_python)
            except RuntimeError:  # no writable cache location: compile in memory
                _compiled = numba.njit(cache=False, nogil=True)(advance_legs_python)
            kernel_kind = "jit"
    return _compiled


def advance_legs(path: np.ndarray, chunks: np.ndarray, ints: np.ndarray,
                 consts: np.ndarray, drive: np.ndarray, bounds: np.ndarray, state: np.ndarray,
                 torque: np.ndarray, out: np.ndarray, n0: int, n1: int) -> None:
    """The compiled kernel on arrays (float64 / int64, C-contiguous; layout: module
    docstring); falls back to :func:`advance_legs_python` without numba."""
    global compile_seconds, loaded_from_cache
    kernel = compiled_kernel()
    if kernel is None:
        advance_legs_python(path, chunks, ints, consts, drive, bounds, state, torque, out, n0,
                            n1)
        return
    if compile_seconds is None:
        start = time.perf_counter()
        kernel(path, chunks, ints, consts, drive, bounds, state, torque, out, n0, n1)
        compile_seconds = time.perf_counter() - start
        stats = getattr(kernel, "stats", None)
        loaded_from_cache = None if kernel_kind == "aot" else bool(
            stats is not None and stats.cache_hits)
        return
    kernel(path, chunks, ints, consts, drive, bounds, state, torque, out, n0, n1)
