"""Regenerate every number and figure in docs/ that comes from a run, or check them.

The pages mark what a run produces as generated blocks::

    <!-- generated: NAME (bench/regenerate_docs.py) -->
    … Markdown written by the block's producer …
    <!-- end generated: NAME -->

and this script rewrites only those blocks (the prose around them is left alone) and
the figures in docs/figures/. :data:`REGISTRY` is the one table of blocks: name → the
page, the producer (a function of :class:`docs_runs.Runs`, which runs the study, the
benchmark, … once, the first time a producer asks) and whether the block is checked.
Timings cannot equal a fresh run: their blocks are *measured, not checked* — written
by a regeneration, skipped by ``--check``.

    python bench/regenerate_docs.py                    # run everything, rewrite the docs
    python bench/regenerate_docs.py --check            # exit 1 with a diff if docs differ
    python bench/regenerate_docs.py --check --only analysis   # every analysis-* block
    python bench/regenerate_docs.py --check --only analysis-anova analysis-figures
    python bench/regenerate_docs.py --only optimizers-held-out --population 5 --print
    python bench/regenerate_docs.py --list             # the blocks, their runs, cost

``--population N`` shrinks the optimiser benchmark's populations for a quick look (the
tables then say so, and ``--check`` against the 50-participant pages fails); ``--print``
prints the blocks instead of writing them; ``--work DIR`` keeps the runs' data.
Exit codes: 0 up to date (or written), 1 ``--check`` found a difference, 2 a mistake
(unknown block, a page without a registered block's markers).
"""

from __future__ import annotations

import argparse
import difflib
import io
import re
import shutil
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import docs_analysis
import docs_optimizers
import docs_simulator
from docs_runs import POPULATION, Runs

ROOT = Path(__file__).resolve().parent.parent
ANALYSIS = "docs/analysis.md"
OPTIMIZERS = "docs/optimizers.md"
SIMULATOR = "docs/simulator.md"
EXIT_DIFFERS = 1
EXIT_USER_ERROR = 2


@dataclass(frozen=True)
class Entry:
    """One generated block (``page`` set) or set of files (``page`` None)."""

    produce: Callable[[Runs], str] | Callable[[Runs], dict[str, bytes]]
    page: str | None
    runs: str  # what it runs, for --list
    checked: bool = True  # False: measured (timings), written but never compared


#: Every generated block: name → page, producer, what it runs. A new block is one
#: producer function and one line here (and its markers in the page).
REGISTRY: dict[str, Entry] = {
    # docs/analysis.md and docs/figures/: the six-participant study (~1–2 min)
    "analysis-timing": Entry(docs_analysis.study_timing, ANALYSIS, "study", checked=False),
    "analysis-optimisation": Entry(docs_analysis.optimisation_table, ANALYSIS, "study"),
    "analysis-anova": Entry(docs_analysis.anova_table, ANALYSIS, "study"),
    "analysis-posthoc": Entry(docs_analysis.posthoc_text, ANALYSIS, "study"),
    "analysis-noise": Entry(docs_analysis.noise_text, ANALYSIS, "study"),
    "analysis-findings": Entry(docs_analysis.findings_text, ANALYSIS, "study"),
    "analysis-figures": Entry(docs_analysis.figures, None, "study"),
    # docs/optimizers.md: the benchmark, two populations × 5 optimisers (~15–30 min)
    "optimizers-held-out": Entry(docs_optimizers.held_out_table, OPTIMIZERS,
                                 "benchmark V51–V100"),
    "optimizers-held-out-timing": Entry(docs_optimizers.held_out_timing, OPTIMIZERS,
                                        "benchmark V51–V100", checked=False),
    "optimizers-chosen": Entry(docs_optimizers.chosen_table, OPTIMIZERS, "benchmark V1–V50"),
    "optimizers-chosen-timing": Entry(docs_optimizers.chosen_timing, OPTIMIZERS,
                                      "benchmark V1–V50", checked=False),
    "optimizers-power": Entry(docs_optimizers.power_table, OPTIMIZERS, "benchmark V51–V100"),
    # docs/simulator.md: true optima of S1–S6 (~20 s), speed (~1 min)
    "simulator-optima": Entry(docs_simulator.optima, SIMULATOR, "true costs of S1–S6"),
    "simulator-speed": Entry(docs_simulator.speed, SIMULATOR, "bench_sim, bench_protocol",
                             checked=False),
    # docs/simulator.md: the calibration targets (~10 min on 2 cores; by hand, like the
    # benchmark: `--check --only simulator-calibration`)
    "simulator-calibration": Entry(docs_simulator.calibration, SIMULATOR,
                                   "bench_calibration V1–V50, 20 studies"),
}

_BLOCK = re.compile(
    r"^<!-- generated: (?P<name>[A-Za-z0-9_-]+) \(bench/regenerate_docs\.py[^)]*\) -->\n"
    r"(?P<body>.*?)"
    r"^<!-- end generated: (?P=name) -->$", re.MULTILINE | re.DOTALL)


class UserError(Exception):
    """A mistake on the command line or in a page's markers: one line, exit code 2."""


def start_marker(name: str, checked: bool = True) -> str:
    """The line that opens block ``name``."""
    note = "" if checked else "; measured, not checked"
    return f"<!-- generated: {name} (bench/regenerate_docs.py{note}) -->"


def end_marker(name: str) -> str:
    """The line that closes block ``name``."""
    return f"<!-- end generated: {name} -->"


def blocks(text: str) -> dict[str, str]:
    """Name → body (with its final newline) of every generated block of a page."""
    found: dict[str, str] = {}
    for m in _BLOCK.finditer(text):
        if m["name"] in found:
            raise UserError(f"block {m['name']} appears twice")
        found[m["name"]] = m["body"]
    return found


def replace_block(text: str, name: str, body: str, checked: bool = True) -> str:
    """``text`` with block ``name``'s body replaced by ``body``; the rest untouched."""
    body = body.rstrip("\n") + "\n"
    for m in _BLOCK.finditer(text):
        if m["name"] == name:
            new = f"{start_marker(name, checked)}\n{body}{end_marker(name)}"
            return text[:m.start()] + new + text[m.end():]
    raise UserError(f"no block {name} in the page (add its markers: "
                    f"'{start_marker(name, checked)}' … '{end_marker(name)}')")


def figure_difference(old: bytes, new: bytes) -> str | None:
    """None when two PNGs show the same pixels, else what differs."""
    if old == new:
        return None
    import matplotlib.image as mpimg
    import numpy as np

    a = mpimg.imread(io.BytesIO(old), format="png")
    b = mpimg.imread(io.BytesIO(new), format="png")
    if a.shape != b.shape:
        return f"size {a.shape[1]}×{a.shape[0]} → {b.shape[1]}×{b.shape[0]} px"
    changed = int(np.any(a != b, axis=-1).sum()) if a.ndim == 3 else int((a != b).sum())
    if changed == 0:
        return None
    return f"{changed} of {a.shape[0] * a.shape[1]} pixels differ"


def reflow(text: str, width: int = 88) -> str:
    """Wrap a block's long prose lines to the pages' width; tables, markers, code and
    short lines stay as they are (a bullet's continuation is indented)."""
    out = []
    for line in text.splitlines():
        if len(line) <= width or line.startswith(("|", "<!--", "```", "    ")):
            out.append(line)
            continue
        out.append(textwrap.fill(line, width, subsequent_indent="  " if line.startswith("- ")
                                 else "", break_long_words=False, break_on_hyphens=False))
    return "\n".join(out)


@dataclass
class Outcome:
    """What one entry found: the differences (empty: up to date)."""

    name: str
    differences: list[str]


def run_entry(name: str, entry: Entry, runs: Runs, pages: dict[str, str], check: bool,
              printing: bool) -> Outcome:
    """Produce one entry; compare it (``check``), print it or put it into ``pages``."""
    produced = entry.produce(runs)
    if entry.page is None:
        assert isinstance(produced, dict)
        diffs = []
        for rel, data in produced.items():
            path = ROOT / rel
            old = path.read_bytes() if path.exists() else b""
            why = "missing" if not old else figure_difference(old, data)
            if why is not None:
                diffs.append(f"{rel}: {why}")
            if not check and not printing and why is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(data)
            if printing:
                print(f"{name}: {rel} ({len(data):,} bytes; {why or 'unchanged'})")
        return Outcome(name, diffs)
    assert isinstance(produced, str)
    text = pages[entry.page]
    old = blocks(text)[name]
    new = reflow(produced).rstrip("\n") + "\n"
    diffs = [] if old == new else ["".join(difflib.unified_diff(
        old.splitlines(keepends=True), new.splitlines(keepends=True),
        f"{entry.page} [{name}]", f"fresh run [{name}]"))]
    if printing:
        print(f"{start_marker(name, entry.checked)}\n{new}{end_marker(name)}\n")
    elif not check:
        pages[entry.page] = replace_block(text, name, new, entry.checked)
    return Outcome(name, diffs)


def selected(only: list[str] | None) -> list[str]:
    """The blocks ``--only`` names: a block's name, or a group (``optimizers``: every
    ``optimizers-*`` block); an unknown name is kept (and refused by the caller)."""
    if not only:
        return list(REGISTRY)
    names: list[str] = []
    for name in only:
        group = [n for n in REGISTRY if n.startswith(name + "-")]
        names += [name] if name in REGISTRY or not group else group
    return list(dict.fromkeys(names))


def parser() -> argparse.ArgumentParser:
    """The command line."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true",
                   help="regenerate into memory; exit 1 with a diff when a checked block "
                        "differs (measured blocks are skipped)")
    p.add_argument("--only", nargs="+", metavar="NAME", default=None,
                   help="only these blocks, or groups of them: analysis, optimizers, "
                        "simulator (see --list)")
    p.add_argument("--no-measured", action="store_true",
                   help="leave the measured (timing) blocks as they are")
    p.add_argument("--population", type=int, default=POPULATION,
                   help=f"virtual participants per benchmark population (default "
                        f"{POPULATION}, what the docs show)")
    p.add_argument("--print", dest="printing", action="store_true",
                   help="print the blocks instead of writing them")
    p.add_argument("--work", type=Path, default=None,
                   help="keep the runs' data in this (new or empty) folder")
    p.add_argument("--list", action="store_true", help="list the blocks and exit")
    return p


def main(argv: list[str] | None = None) -> int:
    """Regenerate or check; the exit code."""
    args = parser().parse_args(argv)
    if args.list:
        for name, e in REGISTRY.items():
            where = e.page or "docs/figures/"
            print(f"{name:<24} {where:<20} {e.runs}"
                  + ("" if e.checked else "  (measured, not checked)"))
        return 0
    names = selected(args.only)
    unknown = [n for n in names if n not in REGISTRY]
    if unknown:
        raise UserError(f"--only: unknown block {', '.join(unknown)} "
                        f"(known: {', '.join(REGISTRY)})")
    if args.population < 2:
        raise UserError(f"--population: must be ≥ 2, got {args.population}")
    skipped = [n for n in names if not REGISTRY[n].checked and (args.check or args.no_measured)]
    names = [n for n in names if n not in skipped]
    if skipped:
        print(f"not {'checked' if args.check else 'measured'} (timings): "
              f"{', '.join(skipped)}", file=sys.stderr)
    pages = {}
    for page in sorted({e.page for e in REGISTRY.values() if e.page}):
        text = (ROOT / page).read_text(encoding="utf-8")
        found = blocks(text)
        for name in found:
            if name not in REGISTRY:
                raise UserError(f"{page}: block {name} is not in bench/regenerate_docs.py's "
                                "REGISTRY")
        pages[page] = text
    for name in names:
        page = REGISTRY[name].page
        if page is not None and name not in blocks(pages[page]):
            raise UserError(f"{page}: no block {name} (add its markers: "
                            f"'{start_marker(name, REGISTRY[name].checked)}' … "
                            f"'{end_marker(name)}')")
    if args.work is not None and args.work.exists() and any(args.work.iterdir()):
        raise UserError(f"--work {args.work}: not empty")
    work = args.work or Path(tempfile.mkdtemp(prefix="hilo-regenerate-docs-"))
    work.mkdir(parents=True, exist_ok=True)
    runs = Runs(work, args.population, log=lambda line: print(line, file=sys.stderr,
                                                             flush=True))
    started = time.monotonic()
    try:
        outcomes = [run_entry(n, REGISTRY[n], runs, pages, args.check, args.printing)
                    for n in names]
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    differing = [o for o in outcomes if o.differences]
    if not args.check and not args.printing:
        for page, text in pages.items():
            path = ROOT / page
            if path.read_text(encoding="utf-8") != text:
                path.write_text(text, encoding="utf-8")
    seconds = time.monotonic() - started
    for o in differing if not args.printing else []:
        for d in o.differences:
            print(d if d.endswith("\n") else d + "\n", end="")
    verb = "differ from a fresh run" if args.check else "rewritten"
    print(f"regenerate_docs: {len(outcomes)} blocks in {seconds:.0f} s; "
          + (f"{len(differing)} {verb}: {', '.join(o.name for o in differing)}"
             if differing else "all up to date"), file=sys.stderr)
    return EXIT_DIFFERS if args.check and differing else 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except UserError as exc:
        print(f"regenerate_docs: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)
