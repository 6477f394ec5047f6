"""``hilo-analyse``: the paper's figures and statistics from a study folder.

    hilo-analyse data/hilo-gait-training                # writes ./analysis/hilo-gait-training/
    hilo-analyse data/hilo-gait-training --out report   # somewhere else
    hilo-analyse data --participants S1 S2 S3           # a data root holding one study; a subset

A user's mistake (no such folder, no participant data) prints one line on stderr and
exits with code 2; a study too small for the statistics gets a reduced report and a
one-line note on stderr.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from hilo_protocol.errors import EXIT_USER_ERROR, UserError
from hilo_protocol.extras import require_extra


def parser() -> argparse.ArgumentParser:
    """The command line."""
    p = argparse.ArgumentParser(
        prog="hilo-analyse",
        description="Figures and statistics of a HILO study (convergence, cost over time, "
                    "validation ANOVAs, noise) from its journals, trials tables and "
                    "recordings. See docs/analysis.md.")
    p.add_argument("study", type=Path,
                   help="the study folder <data_dir>/<study> (or a data root holding one "
                        "study, or one participant's folder)")
    p.add_argument("--out", type=Path, default=None,
                   help="report folder (default: ./analysis/<study>; the data folder is "
                        "never written)")
    p.add_argument("--participants", nargs="+", metavar="ID", default=None,
                   help="analyse only these participants")
    return p


def run(argv: list[str] | None = None) -> int:
    """Parse ``argv``, analyse, write the report; the exit code."""
    args = parser().parse_args(argv)
    require_extra("analysis", "hilo-analyse")
    from hilo_protocol.analysis.loading import load_study
    from hilo_protocol.analysis.report import write_report
    from hilo_protocol.analysis.run import analyse

    study = load_study(args.study, args.participants)
    out = args.out if args.out is not None else Path("analysis") / study.name
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder")
    result = analyse(study)
    report = write_report(result, out)
    for name, why in study.skipped:
        print(f"hilo-analyse: note: skipped {name}: {why}", file=sys.stderr)
    if not (result.two_way or result.one_way):
        reason = "; ".join(result.design.reasons + result.problems) or "no validation data"
        print(f"hilo-analyse: note: reduced report, no ANOVA ({reason})", file=sys.stderr)
    print(f"report: {report}")
    for e in result.two_way + result.one_way:
        print(f"  {e.model} {e.effect}: F({e.df1_used:.3g}, {e.df2_used:.3g}) = {e.F:.3f}, "
              f"p = {e.p:.4f}{' (GG)' if e.corrected else ''}, ηp² = {e.np2:.3f}")
    return 0


def main() -> None:
    """Console-script entry point."""
    logging.basicConfig(level=logging.WARNING, format="hilo-analyse: %(message)s")
    try:
        code = run()
    except UserError as exc:
        print(f"hilo-analyse: error: {exc}", file=sys.stderr)
        code = EXIT_USER_ERROR
    sys.exit(code)


if __name__ == "__main__":
    main()
