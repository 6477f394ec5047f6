"""Exports of a file (or a pair) per recorded trial attempt, with an ``index.csv`` of every
attempt and what is missing from it; the formats plug in a function that writes one."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from hilo_protocol.core_types import LEGS
from hilo_protocol.export.source import Attempt, Participant, Run, Study
from hilo_protocol.export.tables import write_rows
from hilo_protocol.recording.reader import TrialSamples
from hilo_protocol.storage.events import EventName

#: Writes one attempt's files: (samples, participant id, file stem, folder) → the files.
TrialWriter = Callable[[TrialSamples, str, str, Path], list[Path]]

#: The columns of ``index.csv``.
INDEX_COLUMNS: tuple[str, ...] = (
    "participant", "day", "step", "attempt", "status", "phase", "condition", "generation",
    "candidate", "round", "k_hip", "k_knee", "cost", "n_samples", "n_samples_expected",
    "recording", "files", "missing")


@dataclass
class Report:
    """What an export wrote and what it found missing."""

    files: int = 0
    trials: int = 0
    samples: int = 0
    notes: list[str] = field(default_factory=list)


def trained_leg(config: dict) -> int:
    """Index (in :data:`LEGS`) of the participant's trained leg."""
    return LEGS.index(str(config.get("participant", {}).get("trained_leg", "left")))


def stem_of(attempt: Attempt, trial: TrialSamples, used: set[tuple[str, int]]) -> str:
    """``d1-bout2-trial3`` for the attempt that counts (completed, or the only one),
    ``d1-bout2-trial3-attempt1-aborted`` for another."""
    if (attempt.step, attempt.attempt) in used:
        return attempt.stem
    return f"{attempt.stem}-attempt{attempt.attempt}-{trial.status}"


def counted_attempts(participant: Participant) -> set[tuple[str, int]]:
    """Per step, the attempt a reader takes: the one the journal completed (as
    ``trials.csv`` counts it), else the latest recorded."""
    done = {(e["step"], int(e.get("attempt", 1))) for e in participant.journal
            if e["event"] == EventName.trial_completed}
    latest: dict[str, int] = {}
    for a in participant.attempts():
        latest[a.step] = max(latest.get(a.step, 0), a.attempt)
    completed_steps = {step for step, _ in done}
    return done | {(s, n) for s, n in latest.items() if s not in completed_steps}


def index_row(participant: Participant, run: Run, attempt: Attempt, trial: TrialSamples,
              files: list[Path], missing: str | None, out: Path) -> list[object]:
    """The ``index.csv`` row of one attempt."""
    s = attempt.started
    k: list[float | None] = [None, None]
    if trial.stiffness is not None:
        k = [float(v) for v in trial.stiffness[trained_leg(run.config)]]
    cost = (trial.cost or {}).get("total")
    return [participant.id, attempt.day, attempt.step, attempt.attempt, trial.status,
            s.get("phase"), s.get("condition"), s.get("generation"), s.get("candidate"),
            s.get("round"), *k, cost, len(trial), trial.n_samples_expected,
            f"recordings/{run.path.name}", " ".join(str(f.relative_to(out)) for f in files),
            missing]


def export_trials(study: Study, out: Path, write: TrialWriter) -> Report:
    """Every attempt of every participant into ``out/<participant>/``, and ``index.csv``."""
    report = Report()
    rows: list[list[object]] = []
    for participant in study.participants:
        folder = out / participant.id
        folder.mkdir(parents=True, exist_ok=True)
        report.notes.extend(participant.notes)
        used = counted_attempts(participant)
        for run in participant.runs:
            for attempt in run.attempts:
                trial = attempt.load()
                files = write(trial, participant.id, stem_of(attempt, trial, used), folder)
                missing = attempt.missing(run.rate_hz)
                if missing:
                    report.notes.append(f"{participant.id} {missing}")
                rows.append(index_row(participant, run, attempt, trial, files, missing, out))
                report.files += len(files)
                report.trials += 1
                report.samples += len(trial)
                attempt.release()
    write_rows(out / "index.csv", INDEX_COLUMNS, rows, ",", "")
    report.files += 1
    return report
