"""docs/ numbers from runs: bench/regenerate_docs.py's blocks, and the docs against a
fresh run (slow)."""

from __future__ import annotations

import importlib
import io
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import matplotlib.image as mpimg
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "bench"
SCRIPT = BENCH / "regenerate_docs.py"


@pytest.fixture(scope="module")
def regen() -> Any:
    """bench/regenerate_docs.py as a module (bench/ is not a package)."""
    sys.path.insert(0, str(BENCH))
    try:
        yield importlib.import_module("regenerate_docs")
    finally:
        sys.path.remove(str(BENCH))


PAGE = """# A page

Prose with a number, 1.23, that no block owns.

<!-- generated: demo-table (bench/regenerate_docs.py) -->
| a | b |
|---|---|
| 1 | 2 |
<!-- end generated: demo-table -->

More prose.

<!-- generated: demo-time (bench/regenerate_docs.py; measured, not checked) -->
12 s
<!-- end generated: demo-time -->
"""


def test_replace_block_rewrites_only_the_block(regen: Any) -> None:
    new = regen.replace_block(PAGE, "demo-table", "| a | b |\n|---|---|\n| 3 | 4 |")
    assert regen.blocks(new) == {"demo-table": "| a | b |\n|---|---|\n| 3 | 4 |\n",
                                 "demo-time": "12 s\n"}
    before, after = PAGE.split("| 1 | 2 |\n"), new.split("| 3 | 4 |\n")
    assert before == after  # everything outside the block is byte for byte the same
    assert regen.replace_block(new, "demo-table", "| a | b |\n|---|---|\n| 3 | 4 |\n") == new


def test_an_empty_block_is_filled_and_a_missing_one_is_a_user_error(regen: Any) -> None:
    page = "x\n<!-- generated: n (bench/regenerate_docs.py) -->\n<!-- end generated: n -->\ny\n"
    assert regen.blocks(page) == {"n": ""}
    assert regen.replace_block(page, "n", "body") == (
        "x\n<!-- generated: n (bench/regenerate_docs.py) -->\nbody\n"
        "<!-- end generated: n -->\ny\n")
    with pytest.raises(regen.UserError, match="no block other"):
        regen.replace_block(page, "other", "body")


def test_check_reports_a_difference_and_leaves_the_page(regen: Any) -> None:
    pages = {"page.md": PAGE}
    entry = regen.Entry(lambda runs: "| a | b |\n|---|---|\n| 1 | 3 |\n", "page.md", "demo")
    outcome = regen.run_entry("demo-table", entry, None, pages, check=True, printing=False)
    assert pages == {"page.md": PAGE}
    assert len(outcome.differences) == 1
    assert "-| 1 | 2 |" in outcome.differences[0] and "+| 1 | 3 |" in outcome.differences[0]
    same = regen.Entry(lambda runs: "| a | b |\n|---|---|\n| 1 | 2 |", "page.md", "demo")
    assert regen.run_entry("demo-table", same, None, pages, True, False).differences == []
    regen.run_entry("demo-table", entry, None, pages, check=False, printing=False)
    assert regen.blocks(pages["page.md"])["demo-table"].endswith("| 1 | 3 |\n")


def _png(pixels: np.ndarray) -> bytes:
    buf = io.BytesIO()
    mpimg.imsave(buf, pixels, format="png")
    return buf.getvalue()


def test_figures_compare_by_pixels(regen: Any) -> None:
    image = np.zeros((20, 30, 3))
    assert regen.figure_difference(_png(image), _png(image)) is None
    moved = image.copy()
    moved[5, 7] = 1.0
    assert regen.figure_difference(_png(image), _png(moved)) == "1 of 600 pixels differ"
    assert "size" in regen.figure_difference(_png(image), _png(np.zeros((10, 30, 3))))


def test_every_marked_block_in_docs_is_registered_and_every_entry_marked(regen: Any) -> None:
    marked: dict[str, str] = {}
    for page in sorted((ROOT / "docs").glob("*.md")):
        text = page.read_text(encoding="utf-8")
        assert text.count("<!-- generated: ") == text.count("<!-- end generated: "), page
        for name in regen.blocks(text):
            marked[name] = f"docs/{page.name}"
    registered = {n: e.page for n, e in regen.REGISTRY.items() if e.page is not None}
    assert marked == registered
    for name, entry in regen.REGISTRY.items():
        if entry.page is not None:  # a measured block says so in its opening marker
            text = (ROOT / entry.page).read_text(encoding="utf-8")
            assert regen.start_marker(name, entry.checked) in text


def test_groups_and_unknown_blocks(regen: Any) -> None:
    assert regen.selected(["optimizers"]) == [n for n in regen.REGISTRY
                                              if n.startswith("optimizers-")]
    assert regen.selected(["analysis-anova", "analysis-anova"]) == ["analysis-anova"]
    done = subprocess.run([sys.executable, str(SCRIPT), "--only", "nope"], cwd=ROOT,
                          capture_output=True, text=True, check=False)
    assert done.returncode == 2
    assert done.stderr.startswith("regenerate_docs: error: --only: unknown block nope")
    assert done.stderr.count("\n") == 1


# -- the docs against a fresh run (slow: about two minutes on 2 cores) -------------------
@pytest.mark.slow
def test_docs_numbers_match_a_fresh_run() -> None:
    """The six-participant study, its analysis and figures (docs/analysis.md,
    docs/figures/), and the shipped participants' true optima (docs/simulator.md), as a
    fresh run gives them. The optimiser benchmark's blocks are checked by hand:
    ``python bench/regenerate_docs.py --check --only optimizers`` (docs/optimizers.md)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("HILO_")}
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    done = subprocess.run([sys.executable, str(SCRIPT), "--check", "--only", "analysis",
                           "simulator-optima"], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=1200, check=False)
    assert done.returncode == 0, (
        "docs/ no longer match a fresh run; `python bench/regenerate_docs.py --only "
        f"analysis simulator-optima` rewrites them:\n{done.stdout[-6000:]}"
        f"\n{done.stderr[-2000:]}")
