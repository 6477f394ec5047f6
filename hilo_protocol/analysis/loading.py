"""Read a study folder: every participant's journal, trials table and recordings.

The journal is the source of truth for the optimiser's path (``generation_asked`` and
``generation_told``) and for each day's best point and last mean (``day_completed``);
``trials.csv`` gives every trial's cost and condition (rebuilt from the journal if it is
missing or stale); the recordings' ``/steps`` topic gives when each trial started, so
costs can be plotted over time. Nothing here writes a file.
"""

from __future__ import annotations

import io
import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from hilo_protocol.engine.progress import Progress, progress_from_events
from hilo_protocol.engine.trials_table import render_trials_csv
from hilo_protocol.errors import UserError
from hilo_protocol.recording.reader import Recording, list_recordings
from hilo_protocol.recording.schemas import Topic
from hilo_protocol.storage.journal import Event, read_journal

log = logging.getLogger(__name__)

#: Validation conditions in the order figures and tables show them.
CONDITIONS = ("baseline", "best", "last_mean", "no_assistance")


@dataclass
class Generation:
    """One CMA-ES generation: the distribution it was sampled from, its points, costs."""

    number: int
    day: int | None
    mean: np.ndarray  # (2,) [hip, knee] mean of the sampling distribution, Nm/rad
    covariance: np.ndarray  # (2, 2) σ²C of the sampling distribution
    sampled: np.ndarray  # (λ, 2) what the optimiser sampled
    applied: np.ndarray  # (λ, 2) what was applied (clipped to the bounds)
    costs: np.ndarray  # (λ,) cost of each candidate (NaN until told)
    told: bool = False
    mean_after: np.ndarray | None = None  # mean after the update (the next generation's)
    covariance_after: np.ndarray | None = None
    sigma_after: float | None = None


@dataclass
class ParticipantData:
    """Everything the analysis needs of one participant."""

    id: str
    root: Path
    trials: pd.DataFrame  # trials.csv plus trial_index and t_day_min
    generations: list[Generation]
    initial_mean: np.ndarray
    initial_covariance: np.ndarray
    bounds: tuple[np.ndarray, np.ndarray]
    days_completed: list[int]
    day_results: dict[int, Event]  # day → its day_completed event
    timing: str  # "recordings" or "trial order"
    notes: list[str] = field(default_factory=list)

    @property
    def told(self) -> list[Generation]:
        """Generations whose costs were told to the optimiser, in order."""
        return [g for g in self.generations if g.told]

    def mean_path(self) -> tuple[np.ndarray, np.ndarray]:
        """Means ``G1 … G(n+1)`` (the initial mean and the mean after each told
        generation) and the covariance σ²C of each, shapes (n+1, 2) and (n+1, 2, 2)."""
        means = [self.initial_mean] + [g.mean_after for g in self.told]
        covs = [self.initial_covariance] + [g.covariance_after for g in self.told]
        return np.array(means, dtype=float), np.array(covs, dtype=float)

    def best_trial(self) -> pd.Series | None:
        """The optimisation trial with the lowest cost (first on ties)."""
        opt = self.trials[self.trials["phase"] == "optimisation"]
        return None if opt.empty else opt.loc[opt["cost"].idxmin()]


@dataclass
class Study:
    """The participants of one study folder, and those that could not be read."""

    root: Path
    name: str
    participants: list[ParticipantData]
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (folder, reason)

    def validation(self) -> pd.DataFrame:
        """Every validation trial: participant, day, round, condition, cost, k_hip, k_knee."""
        frames = [p.trials[p.trials["phase"] == "validation"].assign(participant=p.id)
                  for p in self.participants]
        columns = ["participant", "day", "round", "condition", "cost", "k_hip", "k_knee",
                   "step"]
        if not frames:
            return pd.DataFrame(columns=columns)
        return pd.concat(frames, ignore_index=True)[columns]

    def all_trials(self) -> pd.DataFrame:
        """Every participant's trials in one table, with a ``participant`` column."""
        frames = [p.trials.assign(participant=p.id) for p in self.participants]
        table = pd.concat(frames, ignore_index=True)
        return table[["participant", *[c for c in table.columns if c != "participant"]]]


# -- finding the participants -----------------------------------------------------------
def _has_journal(path: Path) -> bool:
    return (path / "journal.jsonl").is_file()


def participant_dirs(path: Path) -> tuple[Path, list[Path]]:
    """The study folder and its participant folders, from a study folder, a data root
    holding one study, or one participant's folder. Raises :class:`UserError`."""
    path = Path(path).expanduser()
    if not path.exists():
        raise UserError(f"{path}: no such folder")
    if not path.is_dir():
        raise UserError(f"{path}: not a folder (give a study folder, e.g. data/hilo-gait-training)")
    if _has_journal(path):
        return path.parent, [path]
    found = sorted(p for p in path.iterdir() if p.is_dir() and _has_journal(p))
    if found:
        return path, found
    studies = sorted(p for p in path.iterdir()
                     if p.is_dir() and any(_has_journal(q) for q in p.iterdir() if q.is_dir()))
    if len(studies) == 1:
        return participant_dirs(studies[0])
    if len(studies) > 1:
        names = ", ".join(str(s) for s in studies)
        raise UserError(f"{path} holds several studies; give one of them: {names}")
    raise UserError(f"{path}: no participant data (expected <study>/<participant>/journal.jsonl)")


# -- one participant --------------------------------------------------------------------
def _trials_table(root: Path, events: list[Event], notes: list[str]) -> pd.DataFrame:
    """trials.csv, or the journal's table if the file is missing or disagrees with it."""
    from_journal = render_trials_csv(events)
    csv_path = root / "trials.csv"
    if csv_path.is_file():
        table = pd.read_csv(csv_path)
        journal_table = pd.read_csv(io.BytesIO(from_journal))
        if list(table["step"]) == list(journal_table["step"]):
            return table
        notes.append("trials.csv disagrees with the journal (stale); used the journal's trials")
        return journal_table
    notes.append("no trials.csv; rebuilt the trials table from the journal")
    return pd.read_csv(io.BytesIO(from_journal))


def _generations(progress: Progress, initial_mean: np.ndarray, initial_cov: np.ndarray,
                 trials: pd.DataFrame) -> list[Generation]:
    day_of = {int(g): int(d) for g, d in
              trials.dropna(subset=["generation"])[["generation", "day"]].values}
    out: list[Generation] = []
    mean, cov = initial_mean, initial_cov
    for number in sorted(progress.generations):
        record = progress.generations[number]
        cands = sorted(record.candidates, key=lambda c: c["index"])
        g = Generation(
            number=number, day=day_of.get(number), mean=mean, covariance=cov,
            sampled=np.array([c["sampled"] for c in cands], dtype=float),
            applied=np.array([c["applied"] for c in cands], dtype=float),
            costs=np.full(len(cands), np.nan))
        told = record.told_event
        if told is not None:
            g.told, g.costs = True, np.asarray(told["costs"], dtype=float)
            g.mean_after = np.asarray(told["mean"], dtype=float)
            g.covariance_after = np.asarray(told["covariance"], dtype=float)
            g.sigma_after = float(told["sigma"])
            mean, cov = g.mean_after, g.covariance_after
        out.append(g)
    return out


def _trial_start_times(root: Path) -> dict[str, float]:
    """Step id → seconds from the start of its day to the start of its completed attempt,
    from the recordings' ``/steps`` topic. A resumed session whose timeline would begin
    before the previous one ended (a simulation runs faster than the wall clock) is
    shifted to begin where the previous one ended."""
    origin: dict[int, int] = {}
    last_end: dict[int, int] = {}
    starts: dict[tuple[str, int], float] = {}
    done: dict[str, float] = {}
    for path in list_recordings(root):
        recording = Recording(path)
        config = recording.config() or {}
        day, started = config.get("day"), config.get("started_ns")
        if day is None or started is None:
            continue
        origin.setdefault(day, started)
        shift = max(0, last_end.get(day, started) - started)
        end = started
        for m in recording.messages([Topic.STEPS]):
            d = m.data
            end = max(end, m.log_time_ns)
            if d.get("kind") != "trial":
                continue
            key = (d["step"], int(d.get("attempt") or 0))
            t = (m.log_time_ns + shift - origin[day]) / 1e9
            if d["status"] == "started":
                starts[key] = t
            elif d["status"] == "completed" and key in starts:
                done[d["step"]] = starts[key]
        last_end[day] = end + shift
    return done


def _add_times(root: Path, trials: pd.DataFrame, notes: list[str]) -> str:
    """Add ``trial_index`` and ``t_day_min`` (minutes into the day) to ``trials``."""
    trials["trial_index"] = np.arange(len(trials))
    try:
        times = _trial_start_times(root)
    except Exception as exc:  # a damaged recording must not stop the analysis
        notes.append(f"recordings unreadable ({type(exc).__name__}: {exc}); "
                     "costs plotted by trial order")
        times = {}
    t = trials["step"].map(times)
    if len(trials) and t.notna().all():
        trials["t_day_min"] = t.to_numpy(dtype=float) / 60.0
        return "recordings"
    if len(trials) and times:
        notes.append(f"{int(t.isna().sum())} trial(s) not in the recordings; "
                     "costs plotted by trial order")
    elif len(trials):
        notes.append("no recordings; costs plotted by trial order")
    trials["t_day_min"] = np.nan
    return "trial order"


def load_participant(root: Path) -> ParticipantData:
    """Read one participant folder (raises :class:`UserError` for a corrupt journal)."""
    events = read_journal(root / "journal.jsonl").events
    progress = progress_from_events(events)
    notes: list[str] = []
    trials = _trials_table(root, events, notes)
    first = progress.first_session
    settings: dict[str, Any] = (first or {}).get("settings", {})
    mean0 = np.asarray(settings.get("optimizer.mean0", [200.0, 200.0]), dtype=float)
    sigma0 = float(settings.get("optimizer.sigma0", 150.0))
    bounds = (np.asarray(settings.get("optimizer.lower", [0.0, 0.0]), dtype=float),
              np.asarray(settings.get("optimizer.upper", [400.0, 400.0]), dtype=float))
    day_results = progress.day_results
    timing = _add_times(root, trials, notes)
    return ParticipantData(
        id=str(settings.get("participant.id", root.name)), root=root, trials=trials,
        generations=_generations(progress, mean0, sigma0 ** 2 * np.eye(2), trials),
        initial_mean=mean0, initial_covariance=sigma0 ** 2 * np.eye(2), bounds=bounds,
        days_completed=sorted(day_results), day_results=day_results, timing=timing,
        notes=notes)


def load_study(path: Path | str, participants: Iterable[str] | None = None) -> Study:
    """Every readable participant of the study at ``path`` (optionally only some ids).

    A participant whose journal is corrupt or who has no completed trial is skipped with
    its reason; a study with none left raises :class:`UserError`.
    """
    root, dirs = participant_dirs(Path(path))
    wanted = None if participants is None else set(participants)
    loaded: list[ParticipantData] = []
    skipped: list[tuple[str, str]] = []
    for folder in dirs:
        if wanted is not None and folder.name not in wanted:
            continue
        try:
            data = load_participant(folder)
        except UserError as exc:
            skipped.append((folder.name, str(exc)))
            continue
        if data.trials.empty:
            skipped.append((folder.name, "no completed trial yet"))
            continue
        loaded.append(data)
    if wanted is not None and (missing := wanted - {d.root.name for d in loaded}
                               - {s for s, _ in skipped}):
        raise UserError(f"no participant {', '.join(sorted(missing))} in {root}")
    if not loaded:
        reasons = "; ".join(f"{name}: {why}" for name, why in skipped) or "none found"
        raise UserError(f"{root}: no participant with completed trials ({reasons})")
    name = root.name
    return Study(root=root, name=name, participants=loaded, skipped=skipped)
