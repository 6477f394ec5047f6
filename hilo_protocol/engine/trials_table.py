"""``trials.csv``: one row per completed trial, derived from the journal."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from hilo_protocol.storage.atomic import atomic_write
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import Event

COLUMNS = (
    "day", "step", "phase", "generation", "candidate", "condition", "round",
    "k_hip", "k_knee", "k_hip_sampled", "k_knee_sampled",
    "cost", "cost_effort", "cost_tracking", "cost_stiffness", "status",
)


def _fmt(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def trial_row(event: Event) -> dict[str, str]:
    """The CSV row of one ``trial_completed`` event."""
    sampled = event.get("sampled") or [None, None]
    cost = event["cost"]
    values = {
        "day": event["day"], "step": event["step"], "phase": event["phase"],
        "generation": event.get("generation"), "candidate": event.get("candidate"),
        "condition": event.get("condition"), "round": event.get("round"),
        "k_hip": event["trained_stiffness"][0], "k_knee": event["trained_stiffness"][1],
        "k_hip_sampled": sampled[0], "k_knee_sampled": sampled[1],
        "cost": cost["total"], "cost_effort": cost["effort"],
        "cost_tracking": cost["tracking"], "cost_stiffness": cost["stiffness"],
        "status": event.get("status", "completed"),
    }
    return {k: _fmt(v) for k, v in values.items()}


def _csv_line(values: list[str] | tuple[str, ...]) -> str:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerow(values)
    return buffer.getvalue()


_HEADER = _csv_line(COLUMNS)


class TrialsTable:
    """``trials.csv`` rendered again after every trial, each trial's row only once.

    The session rewrites the file after every trial from the whole journal; the rows of
    earlier trials are kept by the journal's ``seq`` (with the step and attempt), so a
    rewrite formats only the new trial's row.
    """

    def __init__(self) -> None:
        self._rows: dict[tuple[object, object, object], str] = {}

    def render(self, events: list[Event]) -> bytes:
        """What :func:`render_trials_csv` gives for ``events``."""
        rejected = {(e["step"], e["attempt"]) for e in events
                    if e["event"] == EventName.trial_rejected}
        lines = [_HEADER]
        for event in events:
            attempt = (event.get("step"), event.get("attempt"))
            if event["event"] != EventName.trial_completed or attempt in rejected:
                continue
            key = (event.get("seq"), *attempt)
            line = self._rows.get(key) if key[0] is not None else None
            if line is None:
                row = trial_row(event)
                line = _csv_line([row[c] for c in COLUMNS])
                if key[0] is not None:
                    self._rows[key] = line
            lines.append(line)
        return "".join(lines).encode()

    def write(self, path: Path, events: list[Event]) -> None:
        """Atomically rewrite ``path`` from the journal's events."""
        atomic_write(path, self.render(events))


def render_trials_csv(events: list[Event]) -> bytes:
    """CSV text of every completed trial in journal order."""
    return TrialsTable().render(events)


def write_trials_csv(path: Path, events: list[Event]) -> None:
    """Atomically rewrite ``trials.csv`` from the journal's events."""
    atomic_write(path, render_trials_csv(events))
