"""Text tables of numbers, written fast and exactly: every float as Python's ``repr`` (the
shortest text that reads back to the same float64), integers as they are."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def number_lines(columns: Sequence[np.ndarray], sep: str, missing: str) -> list[str]:
    """One line per row of ``columns`` (1-D arrays of one length), NaN as ``missing``."""
    if not columns:
        return []
    lists = [np.asarray(c).tolist() for c in columns]
    text = "\n".join(sep.join(map(repr, row)) for row in zip(*lists, strict=True))
    if "nan" in text:  # only numbers are in the text: "nan" is a NaN
        text = text.replace("nan", missing)
    return text.split("\n") if text else []


def cell(value: Any, missing: str) -> str:
    """One table cell: ``missing`` for None or NaN, floats by ``repr``, lists as JSON."""
    if value is None or (isinstance(value, float) and value != value):
        return missing
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (list, tuple, dict)):
        return json.dumps(value, separators=(",", ":"))
    if isinstance(value, (np.floating, np.integer)):
        value = value.item()
    return repr(value) if isinstance(value, float) else str(value)


def write_rows(path: Path, header: Sequence[str] | None, rows: Sequence[Sequence[Any]],
               sep: str, missing: str) -> None:
    """A table of mixed cells (:func:`cell`), with ``header`` unless it is None."""
    lines = [] if header is None else [sep.join(header)]
    lines += [sep.join(cell(v, missing) for v in row) for row in rows]
    path.write_text("".join(line + "\n" for line in lines), encoding="utf-8")


def write_json(path: Path, data: Any) -> None:
    """A JSON sidecar, indented, UTF-8."""
    path.write_text(json.dumps(data, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
