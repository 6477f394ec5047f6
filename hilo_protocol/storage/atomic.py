"""Durable file writes: fsync'd, and atomic by rename.

Files written here get the same permissions as the journal (which is opened with
``open(..., "ab")``): ``0666 & ~umask``, so a lab's analysis account reads ``trials.csv``
and ``optimizer.state`` exactly when it reads ``journal.jsonl``.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import secrets
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from hilo_protocol.storage.crash import crashpoint

#: The C functions that ``signal.py`` wraps (CPython's ``_signal``): the wrappers convert
#: every number to an enum and back, which made a critical section cost ~60 µs, not ~10
#: (one per recorded second of samples, and per journal line).
_sig: Any = signal
with contextlib.suppress(ImportError):
    _sig = importlib.import_module("_signal")

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_STOP_NUMBERS = frozenset(int(s) for s in _STOP_SIGNALS)
_SIG_BLOCK, _SIG_SETMASK = int(signal.SIG_BLOCK), int(signal.SIG_SETMASK)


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
        note = pending.append
        for signum in _STOP_NUMBERS:
            if _sig.getsignal(signum) is not None:  # None: not installed from Python
                previous[signum] = _sig.signal(signum, lambda n, _f: note(n))
    old = _sig.pthread_sigmask(_SIG_BLOCK, _STOP_NUMBERS)
    try:
        yield
    finally:
        _sig.pthread_sigmask(_SIG_SETMASK, old)  # held signals arrive (noted)
        for number, handler in previous.items():
            _sig.signal(number, handler)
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
