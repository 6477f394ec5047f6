"""The one path tracker: the closest point of the closed, piecewise-linear reference path.

Every part of the tool that needs "the reference point of a pose" uses this definition —
the simulator's compiled loop (inline, proven bit-identical by ``tests/test_one_model.py``),
the CAN host controller, :meth:`ReferencePath.closest_point`, the feedback page and the
analysis:

* the path is the closed polygon through the ``M`` vertices (segment ``h`` runs from
  vertex ``h`` to vertex ``h + 1``, the last one back to vertex 0);
* the reference point is the orthogonal projection of the pose on the segment that is
  closest to it, ``t = clamp(((q − p_h)·s_h) / |s_h|², 0, 1)``, ``r = p_h + t·s_h``, over
  *all* segments (a global search, as the paper describes: no memory of the previous
  sample, no hysteresis);
* ties — two segments at exactly the same squared distance (a vertex shared by two
  segments, or a pose exactly equidistant from two branches of the path) — go to the
  lowest segment index. The result is a pure function of the pose.

Search structure (coarse to fine): the segments are grouped in chunks of
:data:`CHUNK_SEGMENTS` consecutive segments, each with a bounding circle (centre, radius
inflated by :data:`RADIUS_SLACK_RAD` so that rounding can never prune a segment that
attains the minimum). A chunk whose circle is farther from the pose than the best
distance found so far cannot hold the closest point and is skipped; the search starts
with the chunk whose centre is nearest. The answer is therefore exactly that of a
brute-force projection on every segment (``tests/test_path_tracker.py`` checks it with
hypothesis), at a cost of about ``M/32`` circle tests and two or three chunks of
projections per pose.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

#: Consecutive segments per chunk of the coarse search.
CHUNK_SEGMENTS = 32
#: Added to every chunk's bounding radius (radians): far above rounding, far below a pose.
RADIUS_SLACK_RAD = 1e-9
#: Up to this many poses at once are searched one by one on Python floats (a host loop's
#: sample); more are searched vectorised. Both give the same bits.
FEW_POSES = 8


class PathTracker:
    """A closed path prepared for the closest-point search (see the module docstring).

    :attr:`segments` (5, M) holds, row by row, the vertices ``px, py``, the segments to the
    next vertex ``sx, sy`` and ``inv = 1/|segment|²`` (0 for a zero-length segment);
    :attr:`chunks` (3, C) the chunks' bounding circles ``cx, cy, radius``. Both are
    read-only float64, shared by every trial of the process (:meth:`cached`).
    """

    def __init__(self, points: np.ndarray) -> None:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 3:
            raise ValueError("a reference path needs at least 3 (hip, knee) points")
        seg = np.roll(pts, -1, axis=0) - pts
        length2 = seg[:, 0] * seg[:, 0] + seg[:, 1] * seg[:, 1]
        inv = np.where(length2 > 0, 1.0 / np.where(length2 > 0, length2, 1.0), 0.0)
        self.size = int(pts.shape[0])
        self.segments = np.ascontiguousarray(
            np.stack([pts[:, 0], pts[:, 1], seg[:, 0], seg[:, 1], inv]), dtype=np.float64)
        self.segments.flags.writeable = False
        size = self.size
        count = -(-size // CHUNK_SEGMENTS)
        chunks = np.empty((3, count))
        for c in range(count):
            h0 = c * CHUNK_SEGMENTS
            h1 = min(h0 + CHUNK_SEGMENTS, size)
            idx = np.arange(h0, h1 + 1) % size  # the chunk's segments' end points
            ends = pts[idx]
            centre = 0.5 * (ends.min(axis=0) + ends.max(axis=0))
            radius = float(np.sqrt(np.max(np.sum((ends - centre) ** 2, axis=1))))
            chunks[:, c] = centre[0], centre[1], radius * (1.0 + 1e-12) + RADIUS_SLACK_RAD
        self.chunks = np.ascontiguousarray(chunks, dtype=np.float64)
        self.chunks.flags.writeable = False
        self._lists = (self.segments.tolist(), self.chunks.tolist())

    @classmethod
    def cached(cls, points: np.ndarray) -> PathTracker:
        """The tracker of ``points``, built once per process for each distinct path."""
        pts = np.ascontiguousarray(points, dtype=np.float64)
        key = hashlib.blake2b(pts.tobytes() + str(pts.shape).encode()).hexdigest()
        tracker = _CACHE.get(key)
        if tracker is None:
            tracker = _CACHE[key] = cls(pts)
        return tracker

    def closest(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For poses ``q`` (..., 2) [rad]: closest points (..., 2), segments (...) and ``t``.

        The position along the path, in vertices, is ``segment + t`` (divide by ``M`` for
        the path's phase).
        """
        q = np.asarray(q, dtype=np.float64)
        shape = q.shape[:-1]
        flat = q.reshape(-1, 2)
        if flat.shape[0] <= FEW_POSES:  # a host loop's sample: plain floats are faster
            rows = [self._closest_one(x, y) for x, y in flat.tolist()]
            point = np.array([[r[0], r[1]] for r in rows]).reshape(-1, 2)
            seg = np.array([r[2] for r in rows], dtype=np.int64)
            t = np.array([r[3] for r in rows], dtype=np.float64)
        else:
            point, seg, t = _closest_many(self.segments, self.chunks, flat)
        return point.reshape(*shape, 2), seg.reshape(shape), t.reshape(shape)

    def _closest_one(self, q0: float, q1: float) -> tuple[float, float, int, float]:
        """One pose, on Python floats: the compiled loop's search, statement by statement."""
        (px, py, sx, sy, inv), (cx, cy, cr) = self._lists
        size = self.size
        nch = len(cx)
        bc = 0
        bd = math.inf
        for ch in range(nch):
            ex = q0 - cx[ch]
            ey = q1 - cy[ch]
            dj = ex * ex + ey * ey
            if dj < bd:
                bd = dj
                bc = ch
        best = math.inf
        bh = 0
        bt = 0.0
        r0 = r1 = 0.0
        order = [bc] + [ch for ch in range(nch) if ch != bc]
        sb = math.inf
        for ch in order:
            if ch != bc:
                ex = q0 - cx[ch]
                ey = q1 - cy[ch]
                lim = sb + cr[ch]
                if ex * ex + ey * ey > lim * lim:
                    continue
            for h in range(ch * CHUNK_SEGMENTS, min(ch * CHUNK_SEGMENTS + CHUNK_SEGMENTS, size)):
                t = ((q0 - px[h]) * sx[h] + (q1 - py[h]) * sy[h]) * inv[h]
                if t < 0.0:
                    t = 0.0
                elif t > 1.0:
                    t = 1.0
                rx = px[h] + t * sx[h]
                ry = py[h] + t * sy[h]
                ex = q0 - rx
                ey = q1 - ry
                dj = ex * ex + ey * ey
                if dj < best or (dj == best and h < bh):
                    best, bh, bt, r0, r1 = dj, h, t, rx, ry
            if ch == bc:
                sb = math.sqrt(best)
        return r0, r1, bh, bt

    def closest_point(self, q: np.ndarray) -> np.ndarray:
        """The closest point of the path to each pose ``q`` (..., 2) [rad]."""
        return self.closest(q)[0]

    def position(self, q: np.ndarray) -> np.ndarray:
        """Where along the path (in vertices, ``[0, M)``) the closest point of each pose is."""
        _, seg, t = self.closest(q)
        along: np.ndarray = np.mod(seg + t, self.size)
        return along

    def brute_force(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The same answer by projecting every pose on every segment (for tests)."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, 2)
        px, py, sx, sy, inv = self.segments
        d2, t, r0, r1 = _project(q[:, 0:1], q[:, 1:2], px, py, sx, sy, inv)
        h = np.argmin(d2, axis=1)  # first of equals: the lowest segment index
        rows = np.arange(q.shape[0])
        return (np.stack([r0[rows, h], r1[rows, h]], axis=-1), h, t[rows, h])


_CACHE: dict[str, PathTracker] = {}


def _project(q0: np.ndarray, q1: np.ndarray, px: np.ndarray, py: np.ndarray, sx: np.ndarray,
             sy: np.ndarray, inv: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Squared distance, ``t`` and the projected point (broadcast), in the kernel's order.

    The operations are those of the compiled loop (:mod:`hilo_protocol.sim.loop`) one by
    one, so both give the same bits.
    """
    t = ((q0 - px) * sx + (q1 - py) * sy) * inv
    t = np.minimum(np.maximum(t, 0.0), 1.0)
    r0 = px + t * sx
    r1 = py + t * sy
    e0 = q0 - r0
    e1 = q1 - r1
    return e0 * e0 + e1 * e1, t, r0, r1


def _closest_many(segments: np.ndarray, chunks: np.ndarray, q: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The chunked search for poses ``q`` (N, 2), vectorised over poses."""
    n = q.shape[0]
    px, py, sx, sy, inv = segments
    size = px.shape[0]
    cx, cy, cr = chunks
    q0 = q[:, 0:1]
    q1 = q[:, 1:2]
    dx = q0 - cx
    dy = q1 - cy
    centre = np.sqrt(dx * dx + dy * dy)  # (N, C)
    # every point of chunk c is within centre + radius: an upper bound of the best distance
    upper = np.min(centre + cr, axis=1, keepdims=True)
    candidate = centre - cr <= upper * (1.0 + 1e-12) + RADIUS_SLACK_RAD
    best = np.full(n, np.inf)
    seg = np.zeros(n, dtype=np.int64)
    t_best = np.zeros(n)
    r_best = np.zeros((n, 2))
    for c in range(chunks.shape[1]):
        rows = np.nonzero(candidate[:, c])[0]
        if rows.size == 0:
            continue
        h0 = c * CHUNK_SEGMENTS
        h1 = min(h0 + CHUNK_SEGMENTS, size)
        d2, t, r0, r1 = _project(q0[rows], q1[rows], px[h0:h1], py[h0:h1], sx[h0:h1],
                                 sy[h0:h1], inv[h0:h1])
        k = np.argmin(d2, axis=1)
        local = np.arange(rows.size)
        dmin = d2[local, k]
        better = dmin < best[rows]  # chunks in index order: ties keep the lowest index
        rb = rows[better]
        kb = k[better]
        best[rb] = dmin[better]
        seg[rb] = h0 + kb
        t_best[rb] = t[local[better], kb]
        r_best[rb, 0] = r0[local[better], kb]
        r_best[rb, 1] = r1[local[better], kb]
    return r_best, seg, t_best
