"""``hilo-export``'s cost on a two-day participant, as ratios to reading the samples.

Simulates the paper's two-day protocol for S1 through the CLI (``day=all``, 98 trials,
948 000 samples at 100 Hz; ``--quick``: the quick protocol) unless ``--data`` names a
participant's folder, then measures in this process, CPU and wall time:

- reading every trial attempt with ``load_trial`` (the reader's way, one step at a time),
- reading every attempt with the export's single pass per recording (the baseline),
- each format written from a fresh read (the read included).

    python bench/bench_export.py             # the paper's two days
    python bench/bench_export.py --quick     # the quick protocol's two days
    python bench/bench_export.py --data data/hilo-gait-training/S1
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from hilo_protocol.export import FORMATS
from hilo_protocol.export.source import load_study
from hilo_protocol.recording import load_trial


def simulate(folder: Path, quick: bool) -> Path:
    """S1's two days in ``folder``; its participant folder."""
    script = Path(sys.executable).with_name("hilo-protocol")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "hilo_protocol"]
    extra = ["protocol=quick"] if quick else []
    subprocess.run([*command, "+participant=S1", "day=all", "console=plain", *extra],
                   cwd=folder, check=True, capture_output=True)
    return next((folder / "data").glob("*/S1"))


def timed(what: Callable[[], int]) -> tuple[float, float, int]:
    """(CPU s, wall s, samples) of ``what()``."""
    cpu, wall = time.process_time(), time.perf_counter()
    samples = what()
    return time.process_time() - cpu, time.perf_counter() - wall, samples


def read_with_load_trial(root: Path) -> int:
    study = load_study(root)
    return sum(len(load_trial(root, a.step, a.attempt))
               for a in study.participants[0].attempts())


def read_in_one_pass(root: Path) -> int:
    n = 0
    for a in load_study(root).participants[0].attempts():
        n += len(a.load())
        a.release()
    return n


def write(root: Path, fmt: str, out: Path) -> int:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    return FORMATS[fmt](load_study(root), out).samples


def main() -> None:
    """Run the measurements and print the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="the quick protocol's two days")
    p.add_argument("--data", type=Path, default=None, help="a participant's folder")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data or simulate(Path(tmp), args.quick)
        rows = {"read, the export's one pass per recording (baseline)":
                timed(lambda: read_in_one_pass(root))}
        rows["read, load_trial per attempt"] = timed(lambda: read_with_load_trial(root))
        for fmt in FORMATS:
            rows[f"hilo-export {fmt} (read + write)"] = timed(
                lambda fmt=fmt: write(root, fmt, Path(tmp) / "out" / fmt))
    base = rows["read, the export's one pass per recording (baseline)"][0]
    samples = next(iter(rows.values()))[2]
    print(f"{root}: {samples} samples")
    print("| | CPU s | wall s | CPU µs per sample | ratio to the baseline (CPU) |")
    print("| --- | --- | --- | --- | --- |")
    for name, (cpu, wall, _) in rows.items():
        print(f"| {name} | {cpu:.2f} | {wall:.2f} | {cpu / samples * 1e6:.2f} | "
              f"{cpu / base:.2f} |")


if __name__ == "__main__":
    main()
