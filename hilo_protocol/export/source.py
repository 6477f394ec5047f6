"""What an export reads: a study's or one participant's folder, its journal, and every
recorded trial attempt of every session's recording, with what is missing from them.

Nothing here writes a file: the journal is read with :func:`read_journal` (a torn last
line is ignored, not set aside) and the recordings with :mod:`hilo_protocol.recording`.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hilo_protocol.errors import UserError
from hilo_protocol.export.samples import AttemptSamples, read_samples
from hilo_protocol.recording import joint_sample
from hilo_protocol.recording.reader import (
    RecordedMessage,
    Recording,
    TrialSamples,
    list_recordings,
    load_trial,
)
from hilo_protocol.recording.schemas import Topic, joint_columns
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import Event, read_journal

_SESSION = re.compile(r"d(\d+)-session(\d+)(?:\.(\d+))?\.mcap$")


@dataclass
class Attempt:
    """One recorded attempt of a trial step; :meth:`load` reads its samples."""

    participant: Path
    step: str
    attempt: int
    day: int
    started: dict[str, Any]  # its /steps "started" message
    start_ns: int  # its trial_started on the session timeline
    recording: Path
    run: Run | None = field(default=None, repr=False)
    #: How it ended: its /steps "completed"/"aborted" message (in any session's
    #: recording), else the journal's ``trial_completed`` (status "completed"), else None.
    ended: dict[str, Any] | None = None
    _samples: TrialSamples | None = field(default=None, repr=False)

    @property
    def stem(self) -> str:
        """A file name for the attempt: ``d1-bout2-trial3`` (its step id, ``/`` → ``-``)."""
        return self.step.replace("/", "-")

    def load(self) -> TrialSamples:
        """The attempt's samples (read once), as :func:`load_trial` gives them."""
        if self._samples is None:
            found = self.run.samples() if self.run is not None else None
            if found is None:  # format 1: the reader's own way
                self._samples = load_trial(self.participant, self.step, self.attempt)
            else:
                self._samples = self._assemble(found.get((self.step, self.attempt)))
        return self._samples

    def _assemble(self, found: AttemptSamples | None) -> TrialSamples:
        values, log_time_ns = (found or AttemptSamples()).columns()
        col = dict(zip(joint_sample.FLOAT_FIELDS, values.T, strict=True))
        n = len(log_time_ns)

        def joints(quantity: str) -> np.ndarray:
            return np.stack([col[c] for c in joint_columns(quantity)], axis=1).reshape(n, 2, 2)

        ended = self.ended or {}
        status = ended.get("status", "incomplete") if self.ended else "incomplete"
        stiffness = ended.get("stiffness") or self.started.get("stiffness")
        damping = ended.get("damping")
        return TrialSamples(
            step=self.step, attempt=self.attempt, status=status, path=self.recording,
            time_s=col["time_s"], log_time_ns=log_time_ns, angle=joints("angle"),
            reference=joints("reference"), tracking_error=joints("tracking_error"),
            torque=joints("torque"), phase=col["phase"],
            stiffness=None if stiffness is None else np.asarray(stiffness, dtype=float),
            damping=None if damping is None else np.asarray(damping, dtype=float),
            cost=ended.get("cost") if status == "completed" else None,
            discard_s=float(self.started.get("discard_s") or ended.get("discard_s") or 0.0),
            n_samples_expected=ended.get("n_samples") if status != "incomplete" else None,
            reason=ended.get("reason"),
            config=self.run.config if self.run is not None else None)

    def release(self) -> None:
        """Forget the samples (a two-day participant's do not all fit comfortably)."""
        self._samples = None
        if self.run is not None and self is self.run.attempts[-1]:
            self.run.release()

    def missing(self, rate_hz: float) -> str | None:
        """What the recording lacks of this attempt, in one phrase, or None."""
        trial = self.load()
        got = len(trial)
        if trial.status == "incomplete":
            planned = self.started.get("duration_s")
            of = f" of the trial's {planned:g} s" if planned else " of the trial"
            held = trial.time_s[-1] + 1.0 / rate_hz if got else 0.0
            return (f"{self.step} attempt {self.attempt}: the recording stops after "
                    f"{held:.2f} s{of} ({got} samples); the rest was never written")
        if trial.n_samples_expected is not None and got != trial.n_samples_expected:
            return (f"{self.step} attempt {self.attempt}: {got} of "
                    f"{trial.n_samples_expected} samples recorded")
        return None


@dataclass
class Run:
    """One session's recording (``recordings/dN-sessionNN.mcap``)."""

    path: Path
    day: int
    session: int
    complete: bool
    config: dict[str, Any]  # the resolved session config (``/config``'s ``config``)
    started_ns: int  # the session timeline's origin (wall time it opened)
    events: list[RecordedMessage]  # /events, as journaled (with their seq)
    attempts: list[Attempt]
    _samples: dict[tuple[str, int], AttemptSamples] | None = field(default=None, repr=False)
    _read: bool = field(default=False, repr=False)

    @property
    def rate_hz(self) -> float:
        """The device's sample rate."""
        return float(self.config.get("device", {}).get("rate_hz") or 100.0)

    def samples(self) -> dict[tuple[str, int], AttemptSamples] | None:
        """Every sample of the file by (step, attempt), read once (None: format 1)."""
        if not self._read:
            self._samples, self._read = read_samples(self.path), True
        return self._samples

    def release(self) -> None:
        """Forget the samples."""
        self._samples, self._read = None, False

    def event_times(self) -> dict[int, int]:
        """Journal seq → log time (ns) of the event in this recording."""
        return {int(m.data["seq"]): m.log_time_ns for m in self.events if "seq" in m.data}


@dataclass
class Participant:
    """A participant's folder: the journal and every recording, in session order."""

    id: str
    root: Path
    journal: list[Event]
    runs: list[Run]
    notes: list[str] = field(default_factory=list)

    @property
    def config(self) -> dict[str, Any]:
        """The latest session's config."""
        return self.runs[-1].config if self.runs else {}

    def attempts(self) -> Iterator[Attempt]:
        """Every recorded attempt, in recording order."""
        for run in self.runs:
            yield from run.attempts


@dataclass
class Study:
    """The participants to export, and those left out with their reason."""

    root: Path
    name: str
    participants: list[Participant]
    skipped: list[tuple[str, str]] = field(default_factory=list)


# -- finding the participants ---------------------------------------------------------
def _has_journal(path: Path) -> bool:
    return (path / "journal.jsonl").is_file()


def participant_dirs(path: Path) -> tuple[Path, list[Path]]:
    """The study folder and its participant folders, from a study folder, a data root
    holding one study, or one participant's folder. Raises :class:`UserError`."""
    path = Path(path).expanduser()
    if not path.exists():
        raise UserError(f"{path}: no such folder")
    if not path.is_dir():
        raise UserError(f"{path}: not a folder (give a study or a participant folder, "
                        "e.g. data/hilo-gait-training/S1)")
    if _has_journal(path):
        return path.parent, [path]
    subdirs = sorted(p for p in path.iterdir() if p.is_dir())
    found = [p for p in subdirs if _has_journal(p)]
    if found:
        return path, found
    studies = [p for p in subdirs if any(_has_journal(q) for q in p.iterdir() if q.is_dir())]
    if len(studies) == 1:
        return participant_dirs(studies[0])
    if len(studies) > 1:
        names = ", ".join(str(s) for s in studies)
        raise UserError(f"{path} holds several studies; give one of them: {names}")
    what = "an empty folder" if not any(path.iterdir()) else "no journal.jsonl in it"
    raise UserError(f"{path}: no participant data ({what}; expected "
                    "<study>/<participant>/journal.jsonl)")


def load_study(path: Path | str, only: list[str] | None = None) -> Study:
    """The participants of ``path`` that have recordings (optionally only ``only``).

    A participant without a recording or with an unreadable journal is skipped with its
    reason; none left is a :class:`UserError`."""
    root, dirs = participant_dirs(Path(path))
    if only is not None:
        unknown = sorted(set(only) - {d.name for d in dirs})
        if unknown:
            raise UserError(f"no participant {', '.join(unknown)} in {root}")
        dirs = [d for d in dirs if d.name in only]
    participants: list[Participant] = []
    skipped: list[tuple[str, str]] = []
    for folder in dirs:
        try:
            participant = load_participant(folder)
        except UserError as exc:
            skipped.append((folder.name, str(exc)))
            continue
        if not participant.runs:
            skipped.append((folder.name, "no recordings (was it run with record=false?)"))
            continue
        participants.append(participant)
    if not participants:
        reasons = "; ".join(f"{name}: {why}" for name, why in skipped)
        raise UserError(f"{root}: nothing to export ({reasons})")
    studies = {p.config.get("protocol", {}).get("name") for p in participants} - {None}
    name = studies.pop() if len(studies) == 1 else root.name
    return Study(root=root, name=str(name), participants=participants, skipped=skipped)


# -- one participant ------------------------------------------------------------------
def load_participant(root: Path) -> Participant:
    """The journal and the recordings of one participant's folder."""
    journal = read_journal(root / "journal.jsonl").events
    participant = Participant(id=root.name, root=root, journal=journal, runs=[])
    if (root / ".lock").exists():
        participant.notes.append(f"{root.name}: a session holds the folder's .lock (running, "
                                 "or killed): exported what is written so far")
    ends: dict[tuple[str, int], dict[str, Any]] = {}
    for path in list_recordings(root):
        run = _read_run(root, path, ends)
        if run is None:
            participant.notes.append(f"{_rel(path)}: empty (the session was killed as it "
                                     "opened): nothing to export from it")
            continue
        if not run.complete:
            participant.notes.append(f"{_rel(path)}: no summary (the session was killed or "
                                     "its disk filled): exported as far as it reads")
        participant.runs.append(run)
    completed = {(e["step"], int(e.get("attempt", 1))): e for e in journal
                 if e["event"] == EventName.trial_completed}
    for a in participant.attempts():
        a.ended = ends.get((a.step, a.attempt))
        if a.ended is None and (a.step, a.attempt) in completed:
            a.ended = {**completed[(a.step, a.attempt)], "status": "completed"}
    if participant.runs:
        ids = participant.runs[-1].config.get("participant", {}).get("id")
        participant.id = str(ids or root.name)
        participant.notes.extend(_journaled_not_recorded(participant))
    return participant


def _rel(path: Path) -> str:
    return f"{path.parent.parent.name}/{path.parent.name}/{path.name}"


def _read_run(root: Path, path: Path, ends: dict[tuple[str, int], dict[str, Any]]
              ) -> Run | None:
    recording = Recording(path)
    config: dict[str, Any] | None = None
    events: list[RecordedMessage] = []
    attempts: list[Attempt] = []
    for m in recording.messages([Topic.CONFIG, Topic.EVENTS, Topic.STEPS]):
        if m.topic == Topic.CONFIG and config is None:
            config = m.data
        elif m.topic == Topic.EVENTS:
            events.append(m)
        elif m.topic == Topic.STEPS and m.data["kind"] == "trial":
            d = m.data
            key = (d["step"], int(d["attempt"] or 0))
            if d["status"] == "started":
                attempts.append(Attempt(root, d["step"], key[1], int(d["day"]), d,
                                        m.log_time_ns, path))
            else:
                ends[key] = d
    if config is None:
        return None
    match = _SESSION.search(path.name)
    session = int(match.group(2)) if match else 0
    run = Run(path=path, day=int(config["day"]), session=session,
              complete=recording.complete, config=config.get("config") or {},
              started_ns=int(config["started_ns"]), events=events, attempts=attempts)
    for attempt in attempts:
        attempt.run = run
    return run


def _journaled_not_recorded(participant: Participant) -> list[str]:
    """Trials the journal completed whose start no recording holds."""
    recorded = {(a.step, a.attempt) for a in participant.attempts()}
    notes = []
    for e in participant.journal:
        key = (e.get("step"), e.get("attempt", 1))
        if e["event"] == EventName.trial_completed and key not in recorded:
            notes.append(f"{e['step']} attempt {key[1]}: completed in the journal but in no "
                         "recording (its samples are not exported)")
    return notes
