"""One process per participant: an exclusive lock file in the participant's folder.

The lock is an ``flock`` on ``.lock``, which the kernel releases when its holder dies
(kill -9, power loss of the process), so a stale lock is taken over by simply acquiring
it; the file records who holds it, for the message a second process prints. A clean
release removes the file (while still holding the lock); a process that locked a file
another has just removed sees that the path no longer names it and opens the new one, so
two processes never hold "the" lock at once. A killed holder leaves the file: the next
process takes it over and records it as ``stale_lock``. A session that gives up before
writing anything else (its device dead at start) leaves the lock file as it found it
(:meth:`ParticipantLock.release` with ``discard=True``).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

from hilo_protocol.errors import UserError, storage_errors


class ParticipantLocked(UserError):
    """Another live process holds the participant's lock."""


class ParticipantLock:
    """Hold ``<folder>/.lock`` for the life of a session (a context manager).

    A lock file that cannot be made or written (read-only mount, no permission) is a
    :class:`~hilo_protocol.errors.StorageError` naming it.
    """

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / ".lock"
        self._fd: int | None = None
        self._created = False  # this process made the file (a discard removes it)
        self._found = b""  # what the file held before (a discard puts it back)
        self.previous_holder: dict[str, object] | None = None

    def acquire(self) -> None:
        """Take the lock or raise :class:`ParticipantLocked` naming the holder."""
        with storage_errors(self.path):
            fd = self._open_locked()
            try:
                self._found = os.pread(fd, 4096, 0)
                self.previous_holder = _read_holder(fd) or None  # a stale (dead) holder
                info = {"pid": os.getpid(), "host": socket.gethostname(),
                        "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                        "command": " ".join(sys.argv)}
                os.ftruncate(fd, 0)
                os.pwrite(fd, json.dumps(info).encode(), 0)
                os.fsync(fd)
            except BaseException:
                self._discard(fd)
                raise
        self._fd = fd

    def _open_locked(self) -> int:
        """Open and ``flock`` the lock file, the one at :attr:`path` now.

        A process that releases removes the file (under its lock); a process that opened
        that file before the removal then holds a lock on a file no longer there, so it
        checks and opens the new one instead.
        """
        for _ in range(100):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
                self._created = True
            except FileExistsError:
                try:
                    fd = os.open(self.path, os.O_RDWR)
                except FileNotFoundError:
                    continue  # removed in between: make it again
                self._created = False
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _describe(_read_holder(fd))
                os.close(fd)
                raise ParticipantLocked(
                    f"participant folder {self.path.parent} is in use by {holder}; "
                    "wait for it to finish or stop it first") from None
            except BaseException:
                os.close(fd)
                raise
            if _same_file(fd, self.path):
                return fd
            os.close(fd)
        raise OSError(errno.EAGAIN, "the lock file keeps being replaced", str(self.path))

    def release(self, discard: bool = False) -> None:
        """Release the lock and remove the file (removed while still held: see
        :meth:`_open_locked`).

        ``discard=True`` when the session wrote nothing (refused under the lock, device
        dead at start): the lock file is left as it was found — removed if this process
        made it, else its previous content put back.
        """
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        if discard:
            self._discard(fd)
            return
        try:
            with contextlib.suppress(OSError):  # truncating needs no space; never mask
                os.ftruncate(fd, 0)
                if _same_file(fd, self.path):
                    os.unlink(self.path)
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def _discard(self, fd: int) -> None:
        try:
            with contextlib.suppress(OSError):
                if self._created:
                    os.unlink(self.path)  # still locked: see _open_locked
                else:
                    os.ftruncate(fd, 0)
                    os.pwrite(fd, self._found, 0)
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __enter__(self) -> ParticipantLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _same_file(fd: int, path: Path) -> bool:
    try:
        here, there = os.fstat(fd), os.stat(path)
    except FileNotFoundError:
        return False
    return (here.st_dev, here.st_ino) == (there.st_dev, there.st_ino)


def _read_holder(fd: int) -> dict[str, object]:
    try:
        data = os.pread(fd, 4096, 0)
        info = json.loads(data) if data else {}
        return info if isinstance(info, dict) else {}
    except (OSError, ValueError):
        return {}


def _describe(info: dict[str, object]) -> str:
    if not info:
        return "another process"
    return f"process {info.get('pid')} on {info.get('host')} (since {info.get('since')})"
