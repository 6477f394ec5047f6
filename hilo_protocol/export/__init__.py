"""``hilo-export``: a study's or a participant's data in the formats of the lab's other
tools — a BIDS-motion dataset (:mod:`.bids`), OpenSim ``.mot``/``.sto`` files
(:mod:`.opensim`) and a tidy CSV per trial (:mod:`.tidy`). See docs/export.md.

The data folder is only read; the output goes to a folder of its own.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from hilo_protocol.export.bids import export_bids
from hilo_protocol.export.opensim import write_trial as write_opensim
from hilo_protocol.export.source import Study, load_study
from hilo_protocol.export.tidy import write_trial as write_tidy
from hilo_protocol.export.trials import Report, export_trials


def _opensim(study: Study, out: Path) -> Report:
    return export_trials(study, out, write_opensim)


def _csv(study: Study, out: Path) -> Report:
    return export_trials(study, out, lambda trial, pid, stem, folder: [
        write_tidy(trial, pid, folder / f"{stem}.csv")])


#: Every format: its name on the command line → the function that writes it.
FORMATS: dict[str, Callable[[Study, Path], Report]] = {
    "bids": export_bids,
    "opensim": _opensim,
    "csv": _csv,
}

__all__ = ["FORMATS", "Report", "Study", "load_study"]
