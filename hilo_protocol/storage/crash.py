"""Named crash points for kill tests: ``HILO_CRASH_AT=name[:n]`` kills the process there.

The process sends itself SIGKILL the ``n``-th time (default 1st) it passes the named
point, exactly as a power cut would stop it; ``HILO_CRASH_AT=name:n:raise`` raises
:class:`InjectedBug` there instead (a bug in the code, for the internal-error path).
Unset in normal use; costs one dict lookup.
"""

from __future__ import annotations

import os
import signal

_counts: dict[str, int] = {}


class InjectedBug(RuntimeError):
    """What ``HILO_CRASH_AT=name:n:raise`` raises: an unexpected error, as a bug would."""


def _target() -> tuple[str, int, bool] | None:
    spec = os.environ.get("HILO_CRASH_AT")
    if not spec:
        return None
    name, _, rest = spec.partition(":")
    n, _, how = rest.partition(":")
    return name, int(n or 1), how == "raise"


_TARGET = _target()


def crashpoint(name: str) -> None:
    """Die here if ``HILO_CRASH_AT`` names this point (and this is the n-th pass)."""
    if _TARGET is None or _TARGET[0] != name:
        return
    _counts[name] = _counts.get(name, 0) + 1
    if _counts[name] == _TARGET[1]:
        if _TARGET[2]:
            raise InjectedBug(f"injected at {name} (HILO_CRASH_AT)")
        os.kill(os.getpid(), signal.SIGKILL)
