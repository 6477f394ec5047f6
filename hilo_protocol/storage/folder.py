"""The participant's data folder and the files in it (see docs/data-layout.md).

Creating folders never ends in a traceback: a read-only mount, no permission or a file
where a folder should be is a :class:`~hilo_protocol.errors.StorageError` naming the
folder and the cause.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

from hilo_protocol.errors import storage_errors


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

    def create_root(self) -> list[Path]:
        """Make the participant's folder (and missing parents) for its lock.

        Returns the folders this call made, outermost first, for :func:`remove_made` when
        the session is refused before it writes anything else.
        """
        with storage_errors(self.root, "create folder"):
            missing = [p for p in (self.root, *self.root.parents) if not p.exists()]
            self.root.mkdir(parents=True, exist_ok=True)
        return missing[::-1]

    def create(self, recordings: bool = True) -> None:
        """Make the folder and its subfolders (``recordings/`` only if recording)."""
        for folder in (self.root, self.sessions, *([self.recordings] if recordings else [])):
            with storage_errors(folder, "create folder"):
                folder.mkdir(parents=True, exist_ok=True)


def remove_made(folders: list[Path]) -> None:
    """Remove the folders :meth:`ParticipantFolder.create_root` made, if still empty."""
    for folder in reversed(folders):
        with contextlib.suppress(OSError):  # not empty (another process), or already gone
            folder.rmdir()
