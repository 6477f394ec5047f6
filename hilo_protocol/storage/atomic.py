"""Durable file writes: fsync'd, and atomic by rename.

Files written here get the same permissions as the journal (which is opened with
``open(..., "ab")``): ``0666 & ~umask``, so a lab's analysis account reads ``trials.csv``
and ``optimizer.state`` exactly when it reads ``journal.jsonl``.
"""

from __future__ import annotations

import os
import secrets
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hilo_protocol.storage.crash import crashpoint

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def critical_section() -> Iterator[None]:
    """Defer SIGINT and SIGTERM until a write is whole (a second Ctrl-C tears nothing).

    Blocking the signals is not enough on its own: a signal that arrived just before
    the mask was set has already been taken by the C-level handler, and Python would
    run its handler at the next bytecode boundary — inside the write. So in the main
    thread the Python handlers are also swapped for one that only notes the signal; the
    real handlers run once the write is whole.
    """
    pending: list[int] = []
    previous: dict[int, object] = {}
    if threading.current_thread() is threading.main_thread():
        for signum in _STOP_SIGNALS:
            if signal.getsignal(signum) is not None:  # None: not installed from Python
                previous[signum] = signal.signal(signum, lambda n, _f: pending.append(n))
    old = signal.pthread_sigmask(signal.SIG_BLOCK, set(_STOP_SIGNALS))
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)  # held signals arrive (noted)
        for number, handler in previous.items():
            signal.signal(number, handler)  # type: ignore[arg-type]
        for number in dict.fromkeys(pending):
            handler = previous.get(number)
            if callable(handler):
                handler(number, None)
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), number)


def fsync_dir(folder: Path) -> None:
    """Make a rename or a new file in ``folder`` durable."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data``: temporary file, fsync, rename, fsync the folder.

    A reader (or a crash at any instant) sees either the old content or the new, whole.
    """
    with critical_section():
        _atomic_write(Path(path), data)


#: Mode asked for when creating a file; the kernel takes the umask off, as for the journal.
FILE_MODE = 0o666


def _create_temporary(path: Path) -> tuple[int, Path]:
    """A new, empty temporary file beside ``path`` (mode ``FILE_MODE & ~umask``).

    Unlike :func:`tempfile.mkstemp` (always 0600) the umask decides, and reading the
    umask is not needed (``os.umask`` can only be read by setting it, process-wide).
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    while True:
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
        try:
            return os.open(tmp, flags, FILE_MODE), tmp
        except FileExistsError:  # pragma: no cover - 48 random bits
            continue


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = _create_temporary(path)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        crashpoint("atomic.before_rename")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
