"""Reading a rehearsal: every participant folder under a root, with its configuration.

A rehearsal is any set of participant folders (``…/<study>/<participant>/journal.jsonl``)
written by ``hilo-protocol`` on the simulator, usually by a multirun over virtual
participants and optimisers (docs/rehearse.md). Each folder's first session config copy
(``sessions/d1-session01.yaml``) gives back the exact :class:`AppConfig` it ran with,
so the true cost can be computed for the same participant, path, controller, device
limits and cost weights.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hilo_protocol.config.load import load_yaml, validate
from hilo_protocol.config.schema import AppConfig
from hilo_protocol.engine.progress import progress_from_events
from hilo_protocol.errors import UserError
from hilo_protocol.storage.journal import Event, read_journal

__all__ = ["Run", "find_runs", "load_run", "optimizer_label"]


def optimizer_label(settings: dict[str, Any]) -> str:
    """``cmaes/paper``, ``cmaes/pycma``, ``cmaes_noise/pycma``, ``tpe``, ``surrogate``…"""
    name = str(settings.get("optimizer.name", "cmaes"))
    if name in ("cmaes", "cmaes_noise"):
        return f"{name}/{settings.get('optimizer.preset', 'paper')}"
    return name


@dataclass
class Run:
    """One participant's study under one optimiser, as its journal tells it."""

    folder: Path
    app: AppConfig
    label: str  # optimizer_label of its settings
    stiffness: np.ndarray  # (n, 2) applied trained-leg stiffness of optimisation trials
    cost: np.ndarray  # (n,) their Eq. 1 cost, in the order walked
    generation: np.ndarray  # (n,) generation (bout) of each
    told: dict[int, Event]  # generation → its generation_told event
    validation: list[dict[str, Any]] = field(default_factory=list)  # day, round, condition,
    # cost, stiffness of every completed validation trial

    @property
    def participant(self) -> str:
        """The participant id."""
        return self.app.participant.id

    @property
    def seed(self) -> int:
        """The virtual person the simulator played."""
        return int(self.app.participant.seed)

    @property
    def popsize(self) -> int:
        """Trials per generation."""
        return int(self.app.optimizer.popsize)

    def recommended(self, evaluations: int) -> np.ndarray | None:
        """The optimiser's recommendation once ``evaluations`` trials were told."""
        event = self.told.get(evaluations // self.popsize)
        if event is None or evaluations % self.popsize:
            return None
        return np.asarray(event.get("recommended", event["mean"]), dtype=float)

    def best_observed(self, evaluations: int) -> np.ndarray | None:
        """The stiffness of the lowest-cost trial among the first ``evaluations``."""
        if len(self.cost) < evaluations:
            return None
        return self.stiffness[int(np.argmin(self.cost[:evaluations]))]


def load_run(folder: Path) -> Run:
    """Read one participant folder; UserError naming the file if it cannot be used."""
    progress = progress_from_events(read_journal(folder / "journal.jsonl").events)
    first = progress.first_session
    if first is None:
        raise UserError(f"{folder}: the journal has no session")
    config = folder / first.get("config_file", "sessions/d1-session01.yaml")
    if not config.is_file():
        raise UserError(f"{config}: missing (the session's config copy)")
    app = validate(load_yaml(config))
    opt = progress.optimisation_trials()
    validation = [{"day": e["day"], "round": e["round"], "condition": e["condition"],
                   "cost": e["cost"]["total"], "stiffness": e["trained_stiffness"]}
                  for e in progress.completed_trials("validation")]
    return Run(folder=folder, app=app, label=optimizer_label(first.get("settings", {})),
               stiffness=np.array([e["trained_stiffness"] for e in opt], dtype=float
                                  ).reshape(-1, 2),
               cost=np.array([e["cost"]["total"] for e in opt], dtype=float),
               generation=np.array([e["generation"] for e in opt], dtype=int),
               told={g: r.told_event for g, r in progress.generations.items()
                     if r.told_event is not None},
               validation=validation)


def find_runs(root: Path) -> list[Run]:
    """Every participant folder below ``root``, sorted by optimiser label and participant."""
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"{root}: no such folder (give the data_dir of a rehearsal)")
    runs = [load_run(j.parent) for j in sorted(root.rglob("journal.jsonl"))]
    if not runs:
        raise UserError(f"{root}: no participant folders (journal.jsonl) below it")
    return sorted(runs, key=lambda r: (r.label, r.seed, r.participant))
