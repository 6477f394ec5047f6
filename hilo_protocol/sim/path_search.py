"""The reference path prepared for the per-sample closest-point search of the simulator.

The simulated controller takes the reference point as the closest point of the
*piecewise-linear* path (vertex, then projection on the adjacent segment), so the point
moves continuously instead of hopping between vertices; hopping would inject
``B·spacing/dt`` of damping torque noise (tens of Nm at ``K = 200``). The closest vertex
is followed by local descent from the previous sample's vertex; a lookup grid gives the
globally closest vertex in O(1), and the reference jumps there only when it is closer by
more than :data:`HYSTERESIS_RAD` (the global search the paper describes, without
chattering between two branches of the path that are almost equally close).
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from hilo_protocol.reference_path import ReferencePath

#: The reference jumps to another part of the path only when that is closer by this much.
HYSTERESIS_RAD = math.radians(0.5)
#: Cell size and margin of the nearest-vertex lookup grid (radians).
GRID_CELL_RAD = math.radians(1.0)
GRID_MARGIN_RAD = math.radians(30.0)


class PathTables:
    """The path as float64 arrays for the compiled loop, plus a nearest-vertex grid.

    :attr:`arrays` (7, M) holds, row by row, the vertices ``px, py``, the segments to the
    next vertex ``sx, sy``, ``inv`` = 1/|segment|² and the unit tangents ``tx, ty`` (each
    row is also an attribute of that name). ``grid[ix·ny + iy]`` (int64) is the vertex
    nearest to the centre of cell ``(ix, iy)`` of a :data:`GRID_CELL_RAD` grid over the
    path's bounding box widened by :data:`GRID_MARGIN_RAD` (poses outside are clamped to
    the border cells).
    """

    def __init__(self, path: ReferencePath) -> None:
        pts = np.asarray(path.points, dtype=float)
        seg = np.roll(pts, -1, axis=0) - pts
        length2 = np.einsum("ij,ij->i", seg, seg)
        safe = np.where(length2 > 0, length2, 1.0)
        self.path = path
        self.size = int(pts.shape[0])
        self.arrays = np.ascontiguousarray(np.stack([
            pts[:, 0], pts[:, 1], seg[:, 0], seg[:, 1],
            np.where(length2 > 0, 1.0 / safe, 0.0),  # 1/|segment|²
            np.where(length2 > 0, seg[:, 0] / np.sqrt(safe), 0.0),  # unit tangent
            np.where(length2 > 0, seg[:, 1] / np.sqrt(safe), 0.0),
        ]), dtype=np.float64)
        self.arrays.flags.writeable = False  # shared by every trial of the process
        self.px, self.py, self.sx, self.sy, self.inv, self.tx, self.ty = self.arrays
        lo = pts.min(axis=0) - GRID_MARGIN_RAD
        hi = pts.max(axis=0) + GRID_MARGIN_RAD
        cells = np.ceil((hi - lo) / GRID_CELL_RAD).astype(int) + 1
        self.x0, self.y0 = float(lo[0]), float(lo[1])
        self.nx, self.ny = int(cells[0]), int(cells[1])
        self.inv_cell = 1.0 / GRID_CELL_RAD
        self.grid = np.ascontiguousarray(_nearest_vertex_grid(pts, lo, cells), dtype=np.int64)
        self.grid.flags.writeable = False
        self._lists: tuple[list[list[float]], list[int]] | None = None

    def as_lists(self) -> tuple[list[list[float]], list[int]]:
        """:attr:`arrays` and :attr:`grid` as Python lists (the pure-Python loop's input)."""
        if self._lists is None:
            self._lists = (self.arrays.tolist(), self.grid.tolist())
        return self._lists

    @classmethod
    def cached(cls, path: ReferencePath) -> PathTables:
        """Tables of ``path``, computed once per process for each distinct path."""
        key = hashlib.blake2b(np.ascontiguousarray(path.points).tobytes()).hexdigest()
        tables = _CACHE.get(key)
        if tables is None:
            tables = _CACHE[key] = cls(path)
        return tables

    def closest_vertex(self, q: np.ndarray) -> int:
        """The vertex globally closest to the pose ``q`` (2,) (first of equals)."""
        return int(np.argmin(_distance2(np.asarray(q, dtype=float), self.path.points)))

    def project(self, q0: float, q1: float, i: int) -> tuple[float, float]:
        """Closest point to ``(q0, q1)`` on the two segments adjacent to vertex ``i``."""
        px, py, sx, sy, inv = self.as_lists()[0][:5]  # Python floats: fast scalar access
        h = i if (q0 - px[i]) * sx[i] + (q1 - py[i]) * sy[i] > 0.0 else (i - 1) % self.size
        t = min(max(((q0 - px[h]) * sx[h] + (q1 - py[h]) * sy[h]) * inv[h], 0.0), 1.0)
        return px[h] + t * sx[h], py[h] + t * sy[h]


_CACHE: dict[str, PathTables] = {}


def _nearest_vertex_grid(pts: np.ndarray, lo: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Index of the vertex nearest to each cell centre, flattened as ``ix·ny + iy``.

    The squared distance of centre ``(x_i, y_j)`` to vertex ``v`` is ``dx²[i, v] +
    dy²[j, v]``: the same operations as :func:`_distance2` on the centre, computed once
    per row and column of the grid, and the same first-of-equals ``argmin``.
    """
    xs = lo[0] + (np.arange(cells[0]) + 0.5) * GRID_CELL_RAD
    ys = lo[1] + (np.arange(cells[1]) + 0.5) * GRID_CELL_RAD
    dx = xs[:, None] - pts[:, 0]
    dy = ys[:, None] - pts[:, 1]
    dx2 = dx * dx
    dy2 = dy * dy
    out = np.empty((xs.size, ys.size), dtype=np.int64)
    for ix in range(xs.size):
        out[ix] = np.argmin(dx2[ix] + dy2, axis=1)
    return out.reshape(-1)


def _distance2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distances, elementwise (no BLAS: bit-identical in every process)."""
    dx = a[..., 0] - b[..., 0]
    dy = a[..., 1] - b[..., 1]
    return dx * dx + dy * dy
