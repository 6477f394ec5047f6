"""A bounded load generator: busy-loop processes that saturate every core, then stop.

Used by .ci/run (the default suite once on a saturated machine), by tests that show
lock-step does not care about the machine's speed, and by bench/bench_can_loop.py::

    python bench/load.py                       # 2 × os.cpu_count() workers, at most 1 h
    python bench/load.py --workers 4 --seconds 600

It is bounded four ways: each worker ends after ``--seconds``; each worker ends when
its parent does (even after a kill -9 of the parent); the generator itself ends, with
its workers, when the process that started it is gone (a benchmark killed with kill -9
leaves no load behind); SIGTERM/SIGINT end them all. From
Python, :func:`saturate` is a context manager that starts and stops it.
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

#: The longest a load generator runs, whatever it is told (seconds).
MAX_SECONDS = 3600.0


def default_workers() -> int:
    """Twice the cores: more runnable work than the machine can run at once."""
    return 2 * (os.cpu_count() or 1)


def _busy(until: float, parent: int) -> None:
    """Spin until ``until`` (monotonic) or until the parent is gone."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    x = 0
    while time.monotonic() < until and os.getppid() == parent:
        for i in range(20_000):
            x ^= i


def run(workers: int, seconds: float) -> None:
    """Start ``workers`` busy processes for at most ``seconds``; wait for them."""
    until = time.monotonic() + min(seconds, MAX_SECONDS)
    ctx = multiprocessing.get_context("fork") if sys.platform != "win32" else \
        multiprocessing.get_context()
    procs = [ctx.Process(target=_busy, args=(until, os.getpid()), daemon=True)
             for _ in range(workers)]

    def stop(*_: object) -> None:
        for p in procs:
            if p.is_alive():
                p.terminate()
        raise SystemExit(0)

    starter = os.getppid()
    for p in procs:
        p.start()
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    while any(p.is_alive() for p in procs):
        if os.getppid() != starter:  # whoever started us is gone (even by kill -9)
            stop()
        time.sleep(0.2)
    for p in procs:
        p.join()


@contextlib.contextmanager
def saturate(workers: int | None = None, seconds: float = 900.0
             ) -> Iterator[subprocess.Popen[bytes]]:
    """Saturate every core while the ``with`` block runs (a process of its own)."""
    proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--workers",
                             str(workers or default_workers()), "--seconds", str(seconds)])
    try:
        time.sleep(0.2)  # the workers are up
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def main() -> None:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=default_workers())
    parser.add_argument("--seconds", type=float, default=MAX_SECONDS)
    args = parser.parse_args()
    run(max(args.workers, 1), max(args.seconds, 0.0))


if __name__ == "__main__":
    main()
