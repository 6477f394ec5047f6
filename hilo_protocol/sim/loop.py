"""The closed loop of both legs, one sample at a time: a numba-compiled kernel.

The model and the integration scheme are described in :mod:`hilo_protocol.sim.model`.
Everything that does not depend on the loop is precomputed by
:class:`~hilo_protocol.sim.trial.TrialSimulation` (the drive arrays) and by
:func:`leg_constants`; :func:`advance_legs_python` then runs samples ``n0 .. n1-1`` of
both legs on plain arrays. It is written in the subset of Python that numba compiles and
is compiled with ``numba.njit(cache=True)`` (no ``fastmath``: every operation is the
IEEE-754 one CPython performs, in the same order, so the compiled kernel and the
pure-Python function give the same samples bit for bit; ``tests/test_sim_kernel.py``).

The compiled kernel is built on first use (numba is imported then, not at import time)
and cached on disk next to this file, or in numba's user-wide cache when the package
folder is read-only, or not at all when neither is writable. ``HILO_NO_JIT=1`` in the
environment (or numba missing) runs :func:`advance_legs_python` instead: the same
arithmetic, about 30× slower (a whole trial, with its set-up, about 7×).

Array layout of one trial (``n`` samples; ``leg`` first wherever there is one):

* ``path`` (7, M): vertices ``px, py``, segments ``sx, sy``, ``1/|segment|²``, unit
  tangents ``tx, ty`` (:class:`~hilo_protocol.sim.path_search.PathTables`); ``grid`` the
  nearest-vertex lookup grid (int64, flattened); ``ints`` = ``[M, grid nx, grid ny,
  vertices per sample]`` (int64).
* ``consts`` (2, :data:`N_CONSTS`) float64: :func:`leg_constants` of each leg.
* ``drive`` (2, 6, n): intention ``qe0, qe1``, mismatch ``mm0, mm1``, human stiffness
  ``kh0, kh1`` per sample; ``bounds`` (2, B) int64: the first sample of each stride, then
  at least one value > n (never reached).
* ``state`` (2, :data:`STATE_SIZE`) float64, updated in place (layout in
  :class:`~hilo_protocol.sim.trial.TrialSimulation`).
* ``out`` (2, 8, n) float64, written for samples ``n0 .. n1-1``: angle, reference,
  tracking error and torque, (hip, knee) each.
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

from hilo_protocol.sim.model import COCONTRACTION_TORQUE, FELT_STIFFNESS_STRIDES
from hilo_protocol.sim.participant import Participant
from hilo_protocol.sim.path_search import HYSTERESIS_RAD, PathTables

log = logging.getLogger(__name__)

#: Length of a leg's state vector.
STATE_SIZE = 19
#: Length of a leg's constants vector (:func:`leg_constants`).
N_CONSTS = 31
#: Set (to anything but ``""`` or ``"0"``) to run the pure-Python kernel.
NO_JIT_ENV = "HILO_NO_JIT"


def leg_constants(p: Participant, tables: PathTables, stiffness: tuple[float, float],
                  damping: tuple[float, float], torque_limit: float, dead_band: float,
                  rate: float) -> np.ndarray:
    """The loop's constants for one leg, as a float64 vector of :data:`N_CONSTS`.

    ``stiffness`` and ``damping`` are the leg's (hip, knee) gains applied (0 when
    unassisted), ``rate`` the sample rate in Hz.
    """
    k0, k1 = float(stiffness[0]), float(stiffness[1])
    hd0 = float(damping[0]) * rate  # B/dt
    hd1 = float(damping[1]) * rate
    bhw0, bhw1 = p.damping
    kc0, kc1 = p.comfort_stiffness
    gtor0, gtor1 = p.guidance_stiffness
    hyst = HYSTERESIS_RAD
    return np.array([
        k0, k1, hd0, hd1,
        k0 + hd0, k1 + hd1,  # d u / d Δq
        float(torque_limit), float(dead_band), 1.0 / rate, rate, bhw0, bhw1,
        # I/dt² + B_h/dt: the inertial and damping resistance to a pose change in one step
        p.inertia[0] * rate * rate + bhw0 * rate,
        p.inertia[1] * rate * rate + bhw1 * rate,
        1.0 / math.radians(p.stiffening_deg) ** 2,
        hyst, hyst * hyst,
        p.cocontraction_gain / COCONTRACTION_TORQUE,
        1.0 - math.exp(-1.0 / p.cocontraction_strides),
        p.guidance_max, gtor0, gtor1, kc0, kc1,
        p.discomfort_gain / kc0, p.discomfort_gain / kc1,
        1.0 - math.exp(-1.0 / p.guidance_strides),
        1.0 - math.exp(-1.0 / FELT_STIFFNESS_STRIDES),
        tables.x0, tables.y0, tables.inv_cell,
    ], dtype=np.float64)


def path_ints(p: Participant, tables: PathTables, rate: float) -> np.ndarray:
    """``[M, grid nx, grid ny, vertices the phase advances per sample]`` (int64)."""
    size = tables.size
    adv = min(round(size * (1.0 / rate) / p.stride_time_s), size // 4)
    return np.array([size, tables.nx, tables.ny, adv], dtype=np.int64)


def advance_legs_python(path: Any, grid: Any, ints: Any, consts: Any, drive: Any,
                        bounds: Any, state: Any, out: Any, n0: int, n1: int) -> None:
    """Simulate samples ``n0 .. n1-1`` of both legs, in place (layout: module docstring).

    The pure-Python reference of the compiled kernel (:func:`advance_legs`); any
    indexable sequences do (lists run it fastest in CPython).
    """
    px = path[0]
    py = path[1]
    sx = path[2]
    sy = path[3]
    inv = path[4]
    tx = path[5]
    ty = path[6]
    size = ints[0]
    gnx = ints[1]
    gny = ints[2]
    adv = ints[3]
    sqrt = math.sqrt
    exp = math.exp
    for leg in range(2):
        c = consts[leg]
        k0 = c[0]
        k1 = c[1]
        hd0 = c[2]
        hd1 = c[3]
        g0 = c[4]
        g1 = c[5]
        lim = c[6]
        rdb = c[7]
        dt = c[8]
        rate = c[9]
        bhw0 = c[10]
        bhw1 = c[11]
        ia0 = c[12]
        ia1 = c[13]
        ist2 = c[14]
        hyst = c[15]
        hyst2 = c[16]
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
        ox = c[28]
        oy = c[29]
        icell = c[30]
        assisted = (k0 > 0.0) or (k1 > 0.0)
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
        st = state[leg]
        q0 = st[0]
        q1 = st[1]
        w0 = st[2]
        w1 = st[3]
        idx = int(st[4])
        pd0 = st[5]
        pd1 = st[6]
        mh = st[7]
        mk = st[8]
        gh = st[9]
        gk = st[10]
        fh = st[11]
        fk = st[12]
        sh = st[13]
        sk = st[14]
        cnt = st[15]
        bi = int(st[16])
        qp0 = st[17]
        qp1 = st[18]
        nb = lb[bi]
        for n in range(n0, n1):
            # the intention (guided part of the mismatch removed); predictor: the pose
            # moves as intended plus the last velocity deviation
            i0 = qe0s[n] + gh * mm0s[n]
            i1 = qe1s[n] + gk * mm1s[n]
            s0 = q0 + (i0 - qp0) + dt * w0
            s1 = q1 + (i1 - qp1) + dt * w1
            qp0 = i0
            qp1 = i1
            # closest vertex: follow the local minimum from the previous vertex (descent);
            # switch to the lookup grid's global candidate when it is closer by more than
            # the hysteresis margin (no chattering between branches of the path)
            i = idx + adv  # where the phase says the previous vertex has moved to
            if i >= size:
                i -= size
            ex = s0 - px[i]
            ey = s1 - py[i]
            best = ex * ex + ey * ey
            j = i + 1
            if j == size:
                j = 0
            ex = s0 - px[j]
            ey = s1 - py[j]
            dj = ex * ex + ey * ey
            if dj < best:
                step = 1
                i = j
                best = dj
            else:
                step = -1
            while True:
                j = i + step
                if j == size:
                    j = 0
                elif j < 0:
                    j = size - 1
                ex = s0 - px[j]
                ey = s1 - py[j]
                dj = ex * ex + ey * ey
                if dj < best:
                    i = j
                    best = dj
                else:
                    break
            if best > hyst2:  # nothing can be closer by the margin when within it
                gx = int((s0 - ox) * icell)
                if gx < 0:
                    gx = 0
                elif gx >= gnx:
                    gx = gnx - 1
                gy = int((s1 - oy) * icell)
                if gy < 0:
                    gy = 0
                elif gy >= gny:
                    gy = gny - 1
                j = grid[gx * gny + gy]
                ex = s0 - px[j]
                ey = s1 - py[j]
                dj = ex * ex + ey * ey
                if dj < best and sqrt(dj) + hyst < sqrt(best):
                    i = j
                    best = dj
                    for side in range(2):
                        step = 1 if side == 0 else -1
                        while True:
                            j = i + step
                            if j == size:
                                j = 0
                            elif j < 0:
                                j = size - 1
                            ex = s0 - px[j]
                            ey = s1 - py[j]
                            dj = ex * ex + ey * ey
                            if dj < best:
                                i = j
                                best = dj
                            else:
                                break
            idx = i
            # projection on the adjacent segments; N = I - t·tᵀ maps a pose change to the
            # change of the error (N = I where the reference sits on a vertex)
            h = i - 1 if i > 0 else size - 1
            if (s0 - px[i]) * sx[i] + (s1 - py[i]) * sy[i] > 0.0:
                h = i
            t = ((s0 - px[h]) * sx[h] + (s1 - py[h]) * sy[h]) * inv[h]
            if 0.0 < t < 1.0:
                ux = tx[h]
                uy = ty[h]
            else:
                t = 0.0 if t <= 0.0 else 1.0
                ux = 0.0
                uy = 0.0
            r0 = px[h] + t * sx[h]
            r1 = py[h] + t * sy[h]
            n00 = 1.0 - ux * ux
            n01 = -ux * uy
            n11 = 1.0 - uy * uy
            e0 = r0 - s0
            e1 = r1 - s1
            # the participant: stiffness (co-contraction, stiffening), inertia and damping;
            # the step solves  (I/dt² + B_h/dt + k)·x = k·Δ − B_h·w + u(x)  for the pose
            # change x
            h0 = i0 - s0
            h1 = i1 - s1
            ke0 = kh0s[n] * mh * (1.0 + h0 * h0 * ist2)
            ke1 = kh1s[n] * mk * (1.0 + h1 * h1 * ist2)
            a00 = ke0 + ia0
            a11 = ke1 + ia1
            b0 = ke0 * h0 - bhw0 * w0
            b1 = ke1 * h1 - bhw1 * w1
            x0 = 0.0
            x1 = 0.0
            if assisted:
                # inside the dead band with no torque before: no torque now if it stays
                # inside
                quiet = False
                if (pd0 == 0.0 and pd1 == 0.0 and -rdb <= e0 <= rdb and -rdb <= e1 <= rdb):
                    x0 = b0 / a00
                    x1 = b1 / a11
                    ne0 = e0 - n00 * x0 - n01 * x1
                    ne1 = e1 - n01 * x0 - n11 * x1
                    quiet = -rdb <= ne0 <= rdb and -rdb <= ne1 <= rdb
                if not quiet:
                    # dead-band active set at the predictor, then once more at the solution;
                    # z is the torque's gain on the error beyond the band (0 inside it)
                    hp0 = hd0 * pd0
                    hp1 = hd1 * pd1
                    te0 = e0
                    te1 = e1
                    for _ in range(2):
                        if te0 > rdb:
                            f0 = e0 - rdb
                            z0 = g0
                        elif te0 < -rdb:
                            f0 = e0 + rdb
                            z0 = g0
                        else:
                            f0 = 0.0
                            z0 = 0.0
                        if te1 > rdb:
                            f1 = e1 - rdb
                            z1 = g1
                        elif te1 < -rdb:
                            f1 = e1 + rdb
                            z1 = g1
                        else:
                            f1 = 0.0
                            z1 = 0.0
                        m00 = a00 + z0 * n00
                        m01 = z0 * n01
                        m10 = z1 * n01
                        m11 = a11 + z1 * n11
                        c0 = b0 - hp0 + z0 * f0
                        c1 = b1 - hp1 + z1 * f1
                        det = m00 * m11 - m01 * m10
                        x0 = (c0 * m11 - m01 * c1) / det
                        x1 = (m00 * c1 - m10 * c0) / det
                        # torques of the linearised controller; saturation fixes them
                        v0 = z0 * (f0 - n00 * x0 - n01 * x1) - hp0
                        v1 = z1 * (f1 - n01 * x0 - n11 * x1) - hp1
                        s0a = v0 > lim or v0 < -lim
                        s1a = v1 > lim or v1 < -lim
                        if s0a or s1a:
                            if s0a:
                                v0 = lim if v0 > 0.0 else -lim
                                x0 = (b0 + v0) / a00
                            if s1a:
                                v1 = lim if v1 > 0.0 else -lim
                                x1 = (b1 + v1) / a11
                            if not s1a:
                                x1 = (c1 - m10 * x0) / m11
                            elif not s0a:
                                x0 = (c0 - m01 * x1) / m00
                        ne0 = e0 - n00 * x0 - n01 * x1
                        ne1 = e1 - n01 * x0 - n11 * x1
                        if ((ne0 > rdb or ne0 < -rdb) == (z0 != 0.0)
                                and (ne1 > rdb or ne1 < -rdb) == (z1 != 0.0)):
                            break
                        te0 = ne0
                        te1 = ne1
            else:
                x0 = b0 / a00
                x1 = b1 / a11
            q0 = s0 + x0
            q1 = s1 + x1
            w0 += x0 * rate
            w1 += x1 * rate
            proj = ux * x0 + uy * x1
            r0 += ux * proj
            r1 += uy * proj
            e = r0 - q0
            if e > rdb:
                d0 = e - rdb
            elif e < -rdb:
                d0 = e + rdb
            else:
                d0 = 0.0
            e = r1 - q1
            if e > rdb:
                d1 = e - rdb
            elif e < -rdb:
                d1 = e + rdb
            else:
                d1 = 0.0
            u0 = k0 * d0 + hd0 * (d0 - pd0)
            if u0 > lim:
                u0 = lim
            elif u0 < -lim:
                u0 = -lim
            u1 = k1 * d1 + hd1 * (d1 - pd1)
            if u1 > lim:
                u1 = lim
            elif u1 < -lim:
                u1 = -lim
            pd0 = d0
            pd1 = d1
            o_q0[n] = q0
            o_q1[n] = q1
            o_r0[n] = r0
            o_r1[n] = r1
            o_d0[n] = d0
            o_d1[n] = d1
            o_u0[n] = u0
            o_u1[n] = u1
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
        st[4] = float(idx)
        st[5] = pd0
        st[6] = pd1
        st[7] = mh
        st[8] = mk
        st[9] = gh
        st[10] = gk
        st[11] = fh
        st[12] = fk
        st[13] = sh
        st[14] = sk
        st[15] = cnt
        st[16] = float(bi)
        st[17] = qp0
        st[18] = qp1


Kernel = Callable[..., None]

_lock = threading.Lock()
_compiled: Kernel | None = None
#: Seconds the first call of the compiled kernel took to compile or load it (None: not
#: yet called) and whether numba found it in its on-disk cache.
compile_seconds: float | None = None
loaded_from_cache: bool | None = None


def jit_enabled() -> bool:
    """False when ``HILO_NO_JIT`` asks for the pure-Python kernel."""
    return os.environ.get(NO_JIT_ENV, "").strip() in ("", "0")


def compiled_kernel() -> Kernel | None:
    """The numba dispatcher of :func:`advance_legs_python` (None if numba is missing).

    Cached on disk when a cache location is writable; compiled in memory otherwise.
    """
    global _compiled
    if _compiled is not None:
        return _compiled
    with _lock:
        if _compiled is None:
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
    return _compiled


def advance_legs(path: np.ndarray, grid: np.ndarray, ints: np.ndarray, consts: np.ndarray,
                 drive: np.ndarray, bounds: np.ndarray, state: np.ndarray, out: np.ndarray,
                 n0: int, n1: int) -> None:
    """The compiled kernel on arrays (float64 / int64, C-contiguous; layout: module
    docstring); falls back to :func:`advance_legs_python` without numba."""
    global compile_seconds, loaded_from_cache
    kernel = compiled_kernel()
    if kernel is None:
        advance_legs_python(path, grid, ints, consts, drive, bounds, state, out, n0, n1)
        return
    if compile_seconds is None:
        start = time.perf_counter()
        kernel(path, grid, ints, consts, drive, bounds, state, out, n0, n1)
        compile_seconds = time.perf_counter() - start
        stats = getattr(kernel, "stats", None)
        loaded_from_cache = bool(stats is not None and stats.cache_hits)
        return
    kernel(path, grid, ints, consts, drive, bounds, state, out, n0, n1)
