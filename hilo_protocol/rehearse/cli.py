"""``hilo-rehearse``: score a rehearsal of virtual participants on the true cost.

    hilo-rehearse rehearsal                   # every participant folder below ./rehearsal
    hilo-rehearse rehearsal --evaluations 35 70 --participants 6 --jobs 2

Writes ``rehearsal.json`` (the report) and ``regret.csv`` (one row per participant,
method and number of evaluations) into ``--out`` (default: the rehearsal folder) and
prints the regret table and the validation power. A user's mistake prints one line on
stderr and exits with code 2.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
import time
from pathlib import Path

from hilo_protocol.errors import EXIT_USER_ERROR, UserError
from hilo_protocol.extras import require_extra


def parser() -> argparse.ArgumentParser:
    """The command line."""
    p = argparse.ArgumentParser(
        prog="hilo-rehearse",
        description="Relative regret of every optimiser's recommended stiffness on the "
                    "simulator's true cost, paired tests, and the power of the validation "
                    "design, from the participant folders of a rehearsal. See "
                    "docs/rehearse.md.")
    p.add_argument("root", type=Path, help="a data_dir holding the rehearsal's folders")
    p.add_argument("--evaluations", type=int, nargs="+", default=[35, 70],
                   help="score the recommendation after these many evaluations "
                        "(multiples of the population size; default 35 70)")
    p.add_argument("--participants", type=int, default=6,
                   help="participants of the validation design whose power is estimated "
                        "(default 6, the paper's)")
    p.add_argument("--recommended", default=None,
                   help="the method the others are tested against (default: the "
                        "surrogate optimiser's recommendation)")
    p.add_argument("--jobs", type=int, default=None,
                   help="worker processes for the true costs (default: all cores)")
    p.add_argument("--out", type=Path, default=None,
                   help="where rehearsal.json and regret.csv go (default: the root)")
    return p


def run(argv: list[str] | None = None) -> int:
    """Parse ``argv``, score the rehearsal, write and print the report; the exit code."""
    args = parser().parse_args(argv)
    require_extra("rehearse", "hilo-rehearse", modules=("scipy",))
    from hilo_protocol.rehearse.regret import recommendations
    from hilo_protocol.rehearse.report import (
        RECOMMENDED,
        build_report,
        regret_rows,
        report_lines,
        truth_tables,
    )
    from hilo_protocol.rehearse.runs import find_runs

    evaluations = tuple(sorted(set(args.evaluations)))
    if any(n <= 0 for n in evaluations):
        raise UserError(f"--evaluations: must be > 0, got {list(evaluations)}")
    if args.participants < 2:
        raise UserError(f"--participants: must be ≥ 2, got {args.participants}")
    if args.jobs is not None and args.jobs < 1:
        raise UserError(f"--jobs: must be ≥ 1, got {args.jobs}")
    out = args.out or args.root
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder")
    runs = find_runs(args.root)
    if not any(recommendations(r, evaluations) for r in runs):
        raise UserError(f"{args.root}: no run reached {min(evaluations)} evaluations")
    started = time.monotonic()
    seeds = len({r.seed for r in runs})
    print(f"hilo-rehearse: {len(runs)} runs, {seeds} virtual participants, "
          f"{len({r.label for r in runs})} optimisers; computing true costs …", flush=True)
    tables = truth_tables(runs, evaluations, args.jobs)
    rows = regret_rows(runs, tables, evaluations)
    report = build_report(runs, rows, evaluations, args.participants,
                          args.recommended or RECOMMENDED)
    report["seconds"] = time.monotonic() - started
    out.mkdir(parents=True, exist_ok=True)
    (out / "rehearsal.json").write_text(json.dumps(report, indent=2) + "\n")
    with (out / "regret.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    for line in report_lines(report):
        print(line)
    print(f"report: {out / 'rehearsal.json'}, {out / 'regret.csv'} "
          f"({report['seconds']:.0f} s)")
    return 0


def main() -> None:
    """Console-script entry point."""
    logging.basicConfig(level=logging.WARNING, format="hilo-rehearse: %(message)s")
    try:
        code = run()
    except UserError as exc:
        print(f"hilo-rehearse: error: {exc}", file=sys.stderr)
        code = EXIT_USER_ERROR
    sys.exit(code)


if __name__ == "__main__":
    main()
