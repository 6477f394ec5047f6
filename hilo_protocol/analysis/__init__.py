"""Analysis of a HILO study: the paper's figures and statistics from the recorded data.

``hilo-analyse <study folder>`` (:mod:`hilo_protocol.analysis.cli`) reads every
participant's journal, ``trials.csv`` and recordings (:mod:`.loading`), computes the
validation ANOVAs, their assumption checks, post-hoc tests (:mod:`.stats`) and the noise
estimates (:mod:`.noise`), draws the figures (:mod:`.figures`,
:mod:`.validation_figures`) and writes a report folder (:mod:`.report`). From Python::

    from hilo_protocol.analysis import analyse, load_study, write_report
    result = analyse(load_study("data/hilo-gait-training"))
    write_report(result, Path("report"))

The names are imported on first use, so ``hilo-analyse`` can say which extra to install
when pandas or matplotlib is missing (``pip install "hilo-protocol[analysis]"``).
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["Analysis", "Study", "analyse", "load_study", "write_report"]

_WHERE = {"Study": "loading", "load_study": "loading", "write_report": "report",
          "Analysis": "run", "analyse": "run"}


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
