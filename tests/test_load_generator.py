"""bench/load.py, the bounded load generator: it never outlives what started it.

A benchmark or test that starts it and is then killed with kill -9 (no ``finally`` runs)
must not leave busy loops saturating the machine: the generator watches the process
that started it and stops its workers when that process is gone.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

LOAD = Path(__file__).resolve().parents[1] / "bench" / "load.py"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped by init) counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def test_killing_the_starter_with_kill_9_stops_the_generator_and_its_workers() -> None:
    starter = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import subprocess, sys, time
        p = subprocess.Popen([sys.executable, {str(LOAD)!r}, "--workers", "2",
                              "--seconds", "600"])
        print(p.pid, flush=True)
        time.sleep(600)
        """)], stdout=subprocess.PIPE, text=True)
    assert starter.stdout is not None
    with starter.stdout:
        generator = int(starter.stdout.readline())
    deadline = time.monotonic() + 60
    while len(_children(generator)) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    workers = _children(generator)
    assert len(workers) == 2
    starter.send_signal(signal.SIGKILL)
    starter.wait()
    deadline = time.monotonic() + 60  # generous: a liveness bound, not a timing claim
    while any(map(_alive, [generator, *workers])) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(map(_alive, [generator, *workers]))
