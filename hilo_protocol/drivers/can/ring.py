"""The bounded path of samples from the host loop's process to the engine's.

A single-producer, single-consumer ring of fixed-size sample records in shared memory
(a file under ``/dev/shm`` mapped by both processes). The producer never waits: a record
that finds the ring full is dropped and counted (:attr:`SampleRing.dropped`), so a
recorder, console or feedback page that falls behind costs samples on their way to it —
never a stalled loop. Each index is written by one side only, after the data it covers.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import tempfile
from pathlib import Path

import numpy as np

from hilo_protocol.drivers.base import SampleBlock

#: One sample: time, angle (4), reference (4), error (4), torque (4), phase.
RECORD = 18
#: Header: write index, read index, dropped samples (int64 each).
HEADER = 3


class SampleRing:
    """A ring of ``capacity`` samples in the file ``path`` (see the module docstring)."""

    def __init__(self, path: str, capacity: int, owner: bool) -> None:
        self.path = path
        self.capacity = capacity
        self.owner = owner
        size = 8 * (HEADER + capacity * RECORD)
        fd = os.open(path, os.O_RDWR)
        try:
            self._map = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        self._header = np.frombuffer(self._map, dtype=np.int64, count=HEADER)
        self._data = np.frombuffer(self._map, dtype=np.float64, offset=8 * HEADER,
                                   count=capacity * RECORD).reshape(capacity, RECORD)

    @classmethod
    def create(cls, capacity: int) -> SampleRing:
        """A new, empty ring (the engine's side owns and removes its file)."""
        folder = "/dev/shm" if Path("/dev/shm").is_dir() else None
        fd, path = tempfile.mkstemp(prefix="hilo-samples-", dir=folder)
        os.ftruncate(fd, 8 * (HEADER + capacity * RECORD))
        os.close(fd)
        return cls(path, capacity, owner=True)

    @classmethod
    def attach(cls, path: str, capacity: int) -> SampleRing:
        """The producer's view of a ring made by :meth:`create`."""
        return cls(path, capacity, owner=False)

    @property
    def dropped(self) -> int:
        """Samples dropped because the ring was full, since it was made."""
        return int(self._header[2])

    # -- the producer (the loop's process) ----------------------------------------------
    def put(self, block: SampleBlock) -> int:
        """Append what fits of ``block``, never waiting; returns the samples dropped."""
        n = len(block)
        w, r = int(self._header[0]), int(self._header[1])
        room = self.capacity - (w - r)
        take = max(min(n, room), 0)
        if take:
            rows = np.empty((take, RECORD))
            rows[:, 0] = block.time_s[:take]
            rows[:, 1:5] = block.angle[:take].reshape(take, 4)
            rows[:, 5:9] = block.reference[:take].reshape(take, 4)
            rows[:, 9:13] = block.tracking_error[:take].reshape(take, 4)
            rows[:, 13:17] = block.torque[:take].reshape(take, 4)
            rows[:, 17] = block.phase[:take]
            slots = (w + np.arange(take)) % self.capacity
            self._data[slots] = rows
            self._header[0] = w + take  # after the data: the consumer never sees half a row
        if n > take:
            self._header[2] += n - take
        return n - take

    # -- the consumer (the engine's process) --------------------------------------------
    def take(self) -> SampleBlock | None:
        """Every sample written and not yet taken (None if there is none)."""
        w, r = int(self._header[0]), int(self._header[1])
        if w <= r:
            return None
        rows = self._data[np.arange(r, w) % self.capacity].copy()
        self._header[1] = w
        n = len(rows)
        return SampleBlock(rows[:, 0], rows[:, 1:5].reshape(n, 2, 2),
                           rows[:, 5:9].reshape(n, 2, 2), rows[:, 9:13].reshape(n, 2, 2),
                           rows[:, 13:17].reshape(n, 2, 2), rows[:, 17])

    def close(self) -> None:
        """Unmap (and remove the file, on the owner's side)."""
        del self._header, self._data
        with contextlib.suppress(BufferError):
            self._map.close()
        if self.owner:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
