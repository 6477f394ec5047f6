"""The participant's data folder and the files in it (see docs/data-layout.md)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class ParticipantFolder:
    """``<data_dir>/<study>/<participant>/`` and the paths inside it."""

    root: Path

    @staticmethod
    def of(data_dir: str | Path, study: str, participant: str) -> ParticipantFolder:
        """The folder of ``participant`` in ``study`` under ``data_dir``."""
        return ParticipantFolder(Path(data_dir).expanduser().absolute() / study / participant)

    @property
    def journal(self) -> Path:
        """The append-only journal, the source of truth."""
        return self.root / "journal.jsonl"

    @property
    def trials_csv(self) -> Path:
        """One row per completed trial (derived from the journal)."""
        return self.root / "trials.csv"

    @property
    def optimizer_state(self) -> Path:
        """Atomic snapshot of the optimiser's whole state."""
        return self.root / "optimizer.state"

    @property
    def sessions(self) -> Path:
        """Copies of each session's resolved config."""
        return self.root / "sessions"

    @property
    def recordings(self) -> Path:
        """MCAP recordings, one per session (see docs/recordings.md)."""
        return self.root / "recordings"

    def create(self, recordings: bool = True) -> None:
        """Make the folder and its subfolders (``recordings/`` only if recording)."""
        for folder in (self.root, self.sessions, *([self.recordings] if recordings else [])):
            folder.mkdir(parents=True, exist_ok=True)
