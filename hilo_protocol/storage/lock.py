"""One process per participant: an exclusive lock file in the participant's folder.

The lock is an ``flock`` on ``.lock``, which the kernel releases when its holder dies
(kill -9, power loss of the process), so a stale lock is taken over by simply acquiring
it; the file records who holds it, for the message a second process prints. A clean
release removes the file (while still holding the lock); a process that locked a file
another has just removed sees that the path no longer names it and starts again, so two
processes never hold "the" lock at once. A killed holder leaves the file: the next
process takes it over and records it as ``stale_lock``.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

from hilo_protocol.errors import UserError


class ParticipantLocked(UserError):
    """Another live process holds the participant's lock."""


class ParticipantLock:
    """Hold ``<folder>/.lock`` for the life of a session (a context manager)."""

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / ".lock"
        self._fd: int | None = None
        self.previous_holder: dict[str, object] | None = None

    def acquire(self) -> None:
        """Take the lock or raise :class:`ParticipantLocked` naming the holder."""
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _describe(_read_holder(fd))
                os.close(fd)
                raise ParticipantLocked(
                    f"participant folder {self.path.parent} is in use by {holder}; "
                    "wait for it to finish or stop it first") from None
            if _still_named(fd, self.path):
                break
            os.close(fd)  # its holder released and removed it meanwhile: open the new one
        self.previous_holder = _read_holder(fd) or None  # a stale holder (dead), if any
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": " ".join(sys.argv)}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        os.fsync(fd)
        self._fd = fd

    def release(self) -> None:
        """Release the lock and remove the file (removed while still held: see above)."""
        if self._fd is None:
            return
        os.ftruncate(self._fd, 0)
        if _still_named(self._fd, self.path):
            self.path.unlink(missing_ok=True)
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> ParticipantLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _still_named(fd: int, path: Path) -> bool:
    """Whether ``path`` is still the file open as ``fd`` (not removed or replaced)."""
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
