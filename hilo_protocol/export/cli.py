"""``hilo-export``: a study's or a participant's data for the lab's other tools.

    hilo-export bids data/hilo-gait-training          # → ./export/hilo-gait-training-bids/
    hilo-export opensim data/hilo-gait-training/S1    # → ./export/hilo-gait-training-S1-opensim/
    hilo-export csv data/quick --out /tmp/quick-csv --participants S1 S2

The data folder is only read. The export is written beside its output folder and moved
into place when whole, so an interrupted export leaves no half folder; an output folder
that is not empty is refused unless ``--force`` (which replaces it). A user's mistake (an
unknown format, a missing or empty folder, an output folder in the way) is one line on
stderr and exit code 2; an output folder that cannot be written, exit code 4. What a
recording lacks (a killed session's file, a trial cut short) is said in notes on stderr,
and the rest is exported.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from hilo_protocol.errors import (
    EXIT_INTERRUPTED,
    EXIT_STORAGE_ERROR,
    EXIT_USER_ERROR,
    StorageError,
    UserError,
    storage_errors,
)

if TYPE_CHECKING:
    from hilo_protocol.export.trials import Report

PROG = "hilo-export"

EPILOG = """\
examples:
  hilo-export bids data/hilo-gait-training          # -> ./export/hilo-gait-training-bids/
  hilo-export opensim data/hilo-gait-training/S1    # -> ./export/hilo-gait-training-S1-opensim/
  hilo-export csv data/quick --out /tmp/quick-csv --participants S1 S2
  hilo-export bids data/quick --out /tmp/q --force  # replace what is in /tmp/q

exit codes:
  0    exported (notes on stderr name anything a recording lacks)
  2    a mistake in the command or the folder (one line; nothing written)
  4    the output folder cannot be written (one line naming it; nothing left behind)
  130  interrupted (nothing left behind)
"""


class _Parser(argparse.ArgumentParser):
    """argparse with its errors on one line (no usage block), exit code 2."""

    def error(self, message: str) -> NoReturn:
        raise UserError(f"{message} (see {PROG} --help)")


def parser() -> argparse.ArgumentParser:
    """The command line."""
    from hilo_protocol.export import FORMATS

    p = _Parser(
        prog=PROG,
        description="Export a study's or a participant's recorded data (journal, trials, "
                    "MCAP recordings) as a BIDS-motion dataset, OpenSim .mot/.sto files or "
                    "a tidy CSV per trial. The data folder is never written. See "
                    "docs/export.md.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=EPILOG)
    p.add_argument("format", choices=sorted(FORMATS), metavar="FORMAT",
                   help=f"one of {', '.join(sorted(FORMATS))}")
    p.add_argument("source", type=Path, metavar="FOLDER",
                   help="a study folder <data_dir>/<study>, one participant's folder, or a "
                        "data root holding one study")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: ./export/<study>[-<participant>]-<format>)")
    p.add_argument("--force", action="store_true",
                   help="replace the output folder if it is not empty")
    p.add_argument("--participants", nargs="+", metavar="ID", default=None,
                   help="export only these participants")
    return p


def _inside(a: Path, b: Path) -> bool:
    a, b = a.resolve(), b.resolve()
    return a == b or b in a.parents


def check_out(out: Path, source: Path, force: bool) -> None:
    """Refuse an output folder that would touch the data or overwrite without ``force``."""
    if _inside(out, source) or _inside(source, out):
        raise UserError(f"--out {out}: overlaps the data folder {source}, which an export "
                        "never writes; choose a folder outside it")
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise UserError(f"--out {out}: exists and is not a folder")
        if any(out.iterdir()) and not force:
            raise UserError(f"--out {out}: not empty; pass --force to replace it, or choose "
                            "another --out")


def write_out(out: Path, write: Callable[[Path], Report]) -> Report:
    """Run ``write(folder)`` into a fresh folder beside ``out``, then put it at ``out``."""
    with storage_errors(out.parent, "create folder"):
        out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.parent / f".{out.name}.partial-{os.getpid()}"
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    try:
        with storage_errors(partial):
            partial.mkdir()
            result = write(partial)
        with storage_errors(out):
            if out.exists():
                out.rename(old)
            partial.rename(out)
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return result


def run(argv: list[str] | None = None) -> int:
    """Parse ``argv``, export; the exit code."""
    from hilo_protocol.export import FORMATS
    from hilo_protocol.export.source import load_study

    args = parser().parse_args(argv)
    began = time.perf_counter()
    study = load_study(args.source, args.participants)
    single = len(study.participants) == 1 and (args.source / "journal.jsonl").is_file()
    name = f"{study.name}-{study.participants[0].id}" if single else study.name
    out = args.out if args.out is not None else Path("export") / f"{name}-{args.format}"
    check_out(out, study.root, args.force)
    report = write_out(out, lambda folder: FORMATS[args.format](study, folder))
    for pid, why in study.skipped:
        print(f"{PROG}: note: skipped {pid}: {why}", file=sys.stderr)
    for note in report.notes:
        print(f"{PROG}: note: {note}", file=sys.stderr)
    seconds = time.perf_counter() - began
    print(f"{args.format}: {out} ({len(study.participants)} participant(s), "
          f"{report.trials} trial attempts, {report.samples} samples, "
          f"{report.files} files, {seconds:.1f} s)")
    return 0


def _terminated(signum: int, frame: object) -> None:
    raise KeyboardInterrupt  # SIGTERM cleans up as Ctrl-C does


def main() -> None:
    """Console-script entry point."""
    logging.basicConfig(level=logging.WARNING, format=f"{PROG}: %(message)s")
    signal.signal(signal.SIGTERM, _terminated)
    try:
        code = run()
    except UserError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        code = EXIT_USER_ERROR
    except StorageError as exc:
        print(f"{PROG}: storage error: {exc}", file=sys.stderr)
        code = EXIT_STORAGE_ERROR
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; nothing was left in the output folder", file=sys.stderr)
        code = EXIT_INTERRUPTED
    sys.exit(code)


if __name__ == "__main__":
    main()
