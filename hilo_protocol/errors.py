"""Error types that carry a message meant for the operator, not a traceback."""

from __future__ import annotations

import errno
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


class UserError(Exception):
    """A mistake in the user's input (config, command line, data folder state).

    The CLI prints the message on one line and exits with :data:`EXIT_USER_ERROR`;
    nothing has been written when it is raised.
    """


class DeviceFault(Exception):
    """The device reported a fault or stopped answering; the trial is aborted."""


class StorageError(Exception):
    """The data folder cannot be read or written: a full disk, a read-only mount, no
    permission, a file where a folder should be.

    Never a device fault: drivers let it pass (after the safe state) and the session
    stops at once, keeping everything already durable; it is reported on one line (the
    message names the path and the cause) and the process exits with
    :data:`EXIT_STORAGE_ERROR`. Rerunning the same command once the folder is fixed
    resumes where the session stopped.
    """

    def __init__(self, path: str | Path, cause: str, doing: str = "write") -> None:
        super().__init__(f"cannot {doing} {path}: {cause}")
        self.path = Path(path)
        self.cause = cause

    @classmethod
    def from_os_error(cls, path: str | Path, exc: OSError, doing: str = "write"
                      ) -> StorageError:
        """The error for ``exc``, raised while doing ``doing`` to ``path``."""
        return cls(path, storage_cause(exc, path), doing)


#: What the operator does after a :class:`StorageError` (said on the error's line).
STORAGE_HINT = ("fix the data folder (free space, permissions, mount) and rerun the same "
                "command; it resumes where it stopped")


def storage_cause(exc: OSError, path: str | Path | None = None) -> str:
    """The cause of ``exc`` in a few words, e.g. ``no space left on device``.

    For a file where a folder should be, the file is named when it is not ``path``.
    """
    if exc.errno in (errno.EEXIST, errno.ENOTDIR):
        target = Path(os.fsdecode(exc.filename)) if exc.filename is not None else Path(path or "")
        in_way = next((p for p in (*reversed(target.parents), target) if _is_file(p)),
                      target)
        named = in_way != Path(path or "")
        return "a file is where a folder should be" + (f" ({in_way})" if named else "")
    if exc.errno is not None:
        text = os.strerror(exc.errno)
        return text[:1].lower() + text[1:]
    return str(exc) or type(exc).__name__


def _is_file(path: Path) -> bool:
    try:
        return path.exists() and not path.is_dir()
    except OSError:
        return False


@contextmanager
def storage_errors(path: str | Path, doing: str = "write") -> Iterator[None]:
    """Turn an :class:`OSError` inside the block into a :class:`StorageError` on ``path``."""
    try:
        yield
    except OSError as exc:
        raise StorageError.from_os_error(path, exc, doing) from exc


class SessionInterrupted(BaseException):
    """Ctrl-C, SIGTERM or the operator's stop: the session stops safely, resumable."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.signal_name = reason


#: The stops a signal asked for (their reasons, e.g. ``"SIGTERM"``) that the session has
#: not acted on yet (:func:`request_stop`).
_stop_requests: list[str] = []


def request_stop(reason: str) -> SessionInterrupted:
    """Note that a signal asked the session to stop; the exception that says so.

    A signal handler raises this exception wherever the main thread happens to be. Where
    that is a finaliser (``__del__``, a weakref callback, a generator closed by the garbage
    collector) Python prints the exception and drops it; where it is code that wraps what
    it raises (``__set_name__`` while a module is imported, in the first trial: a
    ``RuntimeError``) a handler for ``Exception`` can swallow it. The request outlives the
    exception: :func:`raise_pending_stop` raises it again at the engine's next safe point,
    so a stop is never lost (a lost one leaves the session running after its SIGTERM).
    """
    _stop_requests.append(reason)
    return SessionInterrupted(reason)


def raise_pending_stop() -> None:
    """Raise the :class:`SessionInterrupted` of a stop asked for and not acted on yet.

    Called in the main thread at the engine's safe points (every block of a trial, every
    poll of a break or a pause); a no-op elsewhere and when no stop is pending.
    """
    if _stop_requests and threading.current_thread() is threading.main_thread():
        raise SessionInterrupted(_stop_requests[0])


def stop_handled() -> None:
    """The session is acting on the stop (or its signal handlers are gone): forget it."""
    _stop_requests.clear()


def interruption_in(exc: BaseException) -> SessionInterrupted | None:
    """The :class:`SessionInterrupted` ``exc`` is, or was raised from or during, if any
    (a stop wrapped in another exception is still a stop, never a fault or a bug)."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        if isinstance(current, SessionInterrupted):
            return current
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return None


class TrialRejected(Exception):
    """The operator rejected the running trial; it is re-run with the same candidate."""


#: Exit code for a user's mistake (bad config, wrong day, participant locked, ...).
EXIT_USER_ERROR = 2
#: Exit code after Ctrl-C or SIGTERM: the session stopped safely and can be resumed.
EXIT_INTERRUPTED = 130
#: Exit code after a device fault or emergency stop: safe state reached, resumable.
EXIT_DEVICE_FAULT = 3
#: Exit code when the data folder cannot be written (full, read-only, no permission):
#: safe state reached, nothing durable lost, resumable once the folder is fixed.
EXIT_STORAGE_ERROR = 4
#: Exit code after an internal error (a bug in hilo-protocol, not the user's input; BSD's
#: EX_SOFTWARE): safe state reached, the traceback saved beside the session's config
#: copy, nothing journaled lost, resumable.
EXIT_INTERNAL_ERROR = 70
