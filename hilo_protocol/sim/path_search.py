"""The reference path as the compiled loop reads it: the one tracker's tables.

The simulator's reference point is the closest point of the closed piecewise-linear
path, exactly as everywhere else in the tool (:mod:`hilo_protocol.path_tracker`); the
kernel inlines that search on the tables of :class:`~hilo_protocol.path_tracker.PathTracker`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hilo_protocol.path_tracker import PathTracker
from hilo_protocol.reference_path import ReferencePath


class PathTables:
    """The path's tracker tables for the loop: :attr:`arrays` (5, M), :attr:`chunks` (3, C).

    ``arrays`` holds the vertices ``px, py``, the segments ``sx, sy`` and ``1/|segment|²``
    (:attr:`PathTracker.segments`); ``chunks`` the bounding circles of the coarse search.
    """

    def __init__(self, path: ReferencePath) -> None:
        self.path = path
        self.tracker = PathTracker.cached(path.points)
        self.size = self.tracker.size
        self.arrays = self.tracker.segments
        self.chunks = self.tracker.chunks
        self._lists: tuple[list[list[float]], list[list[float]]] | None = None

    @classmethod
    def cached(cls, path: ReferencePath) -> PathTables:
        """Tables of ``path`` (the tracker behind them is built once per process)."""
        return cls(path)

    def as_lists(self) -> tuple[list[list[float]], list[list[float]]]:
        """:attr:`arrays` and :attr:`chunks` as Python lists (the pure-Python loop's input)."""
        if self._lists is None:
            self._lists = (self.arrays.tolist(), self.chunks.tolist())
        return self._lists

    def closest_point(self, q: Any) -> np.ndarray:
        """The closest point of the path to each pose ``q`` (..., 2) [rad]."""
        return self.tracker.closest_point(q)
