"""Real-time settings of the host loop's process: scheduling, locked memory, CPUs, GC.

:func:`apply_realtime` asks the OS for each setting the device profile names and says
what it got: a refusal (no privilege: ``EPERM``) is reported, never raised — the loop
runs anyway, with normal scheduling, and the driver says so once (docs/can.md §10).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from dataclasses import asdict, dataclass
from typing import Any

#: mlockall flags (Linux, <sys/mman.h>).
MCL_CURRENT, MCL_FUTURE = 1, 2
#: prctl option naming the calling thread (Linux, <linux/prctl.h>).
PR_SET_NAME = 15


@dataclass(frozen=True)
class RealtimeReport:
    """What the loop's process asked the OS for and what it got."""

    scheduling: str  # "SCHED_FIFO 80" or "normal"
    refused: str | None  # why real-time scheduling was refused (None: granted or not asked)
    memory_locked: bool
    memory_refused: str | None
    cpus: tuple[int, ...] | None  # the affinity set (None: not asked)
    cpus_refused: str | None
    pid: int

    @property
    def realtime(self) -> bool:
        """Real-time scheduling is in force."""
        return self.scheduling != "normal"

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form (the journal, the benchmark)."""
        out = asdict(self)
        out["cpus"] = None if self.cpus is None else list(self.cpus)
        return out


def _reason(exc: OSError) -> str:
    name = {1: "EPERM", 12: "ENOMEM", 22: "EINVAL"}.get(exc.errno or 0, f"errno {exc.errno}")
    return f"{name}: {exc.strerror or exc}"


def lock_memory() -> str | None:
    """mlockall(MCL_CURRENT | MCL_FUTURE); None on success, else why not."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError as exc:
        return f"no libc: {exc}"
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        errno = ctypes.get_errno()
        return _reason(OSError(errno, os.strerror(errno)))
    return None


def name_process(name: str) -> None:
    """The name ``ps``, ``top`` and ``/proc/<pid>/comm`` show (Linux; at most 15 bytes)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(PR_SET_NAME, ctypes.c_char_p(name.encode()[:15]), 0, 0, 0)
    except (OSError, AttributeError):
        pass


def apply_realtime(priority: int, cpus: tuple[int, ...] | None, lock: bool) -> RealtimeReport:
    """Ask for SCHED_FIFO ``priority`` (0: don't), pin to ``cpus``, lock memory.

    Call it first thing in the process, before its threads start: Linux schedules per
    thread, and threads inherit their creator's policy and affinity.
    """
    refused = cpus_refused = memory_refused = None
    scheduling = "normal"
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            scheduling = f"SCHED_FIFO {priority}"
        except (OSError, AttributeError) as exc:
            refused = _reason(exc) if isinstance(exc, OSError) else "not supported here"
    if cpus is not None:
        try:
            os.sched_setaffinity(0, set(cpus))
        except (OSError, AttributeError) as exc:
            cpus_refused = _reason(exc) if isinstance(exc, OSError) else "not supported here"
    memory_locked = False
    if lock:
        memory_refused = lock_memory()
        memory_locked = memory_refused is None
    return RealtimeReport(scheduling, refused, memory_locked, memory_refused, cpus,
                          cpus_refused, os.getpid())


def quiet_gc() -> None:
    """No collector pauses: everything alive now is frozen, automatic collection is off
    (the caller collects between trials with :func:`collect_between_trials`)."""
    gc.collect()
    gc.freeze()
    gc.disable()


def collect_between_trials() -> None:
    """Collect the cycles a trial left (no trial runs: nothing to delay)."""
    gc.collect()
