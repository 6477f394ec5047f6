"""Where a lab's reference path CSV is, pinned for a participant's whole study.

A relative ``path.csv_file`` is looked up in the folder the command runs in, then in
each ``--config-dir`` (the first that has it). When a participant's study begins, the
file found and the SHA-256 of its bytes are journaled (``session_started`` →
``path_file``); every later session of that participant, from any folder, reads the
journaled file and refuses to go on if it is gone or its contents changed.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hilo_protocol.config.schema import PathSource, ReferencePathConfig
from hilo_protocol.errors import UserError
from hilo_protocol.storage.events import EventName


@dataclass(frozen=True)
class PathFile:
    """A participant's reference path file: as typed, where it was found, its digest."""

    typed: str  # path.csv_file as the config gave it
    file: str  # the absolute path it was found at
    sha256: str  # of the file's bytes

    def journal(self) -> dict[str, str]:
        """The record journaled in ``session_started``."""
        return {"typed": self.typed, "file": self.file, "sha256": self.sha256}

    @classmethod
    def from_journal(cls, record: Any) -> PathFile | None:
        """The record of :meth:`journal`, or None if ``record`` is not one."""
        if not isinstance(record, dict) or not all(
                isinstance(record.get(k), str) for k in ("typed", "file", "sha256")):
            return None
        return cls(record["typed"], record["file"], record["sha256"])


def config_dirs() -> list[Path]:
    """The ``--config-dir`` folders of this Hydra run ([] outside one)."""
    from hydra.core.hydra_config import HydraConfig

    from hilo_protocol.resources import conf_dir

    try:
        sources = HydraConfig.get().runtime.config_sources
    except ValueError:  # not in a Hydra app (tests, the rehearsal's own composition)
        return []
    shipped = conf_dir().resolve()
    return [Path(s.path) for s in sources
            if s.schema == "file" and Path(s.path).resolve() != shipped]


def search_folders() -> list[Path]:
    """Where a relative ``path.csv_file`` is looked for, in order."""
    return [Path.cwd(), *config_dirs()]


def locate(typed: str, folders: Sequence[Path] | None = None) -> Path:
    """The absolute path of the file ``typed`` names, or a :class:`UserError` saying where
    it was looked for. A relative name is tried in each of ``folders`` (default
    :func:`search_folders`) in turn."""
    name = Path(typed).expanduser()
    if name.is_absolute():
        if name.is_file():
            return name
        raise UserError(f"reference path file not found: {name}")
    folders = search_folders() if folders is None else list(folders)
    for folder in folders:
        candidate = Path(folder).absolute() / name
        if candidate.is_file():
            return candidate.resolve()
    where = ", ".join(str(Path(f).absolute()) for f in folders)
    raise UserError(f"reference path file not found: {typed} (looked in {where}; "
                    "give path.csv_file=/full/path/to/file.csv, or run from its folder)")


def file_sha256(file: Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    return hashlib.sha256(Path(file).read_bytes()).hexdigest()


def journaled_path_file(events: Sequence[dict[str, Any]]) -> PathFile | None:
    """The path file the participant's latest session journaled (None: none did)."""
    for event in reversed(events):
        if event.get("event") == EventName.session_started:
            record = PathFile.from_journal(event.get("path_file"))
            if record is not None:
                return record
    return None


def pin_path_file(cfg: ReferencePathConfig, journaled: PathFile | None, participant: str,
                  accept_change: bool = False,
                  folders: Sequence[Path] | None = None) -> PathFile | None:
    """The path file a session of ``participant`` uses (None for a path that is no file).

    Once journaled, the same ``path.csv_file`` means the journaled file, from whichever
    folder the command runs; it must still exist and hold the same bytes (unless
    ``accept_change``: ``accept_config_change=true``). A ``path.csv_file`` never journaled
    (a new study, a journal written before files were pinned, or another file given on
    purpose) is looked up with :func:`locate`.
    """
    if cfg.source != PathSource.csv or not cfg.csv_file:
        return None
    if journaled is not None and cfg.csv_file in (journaled.typed, journaled.file):
        file = Path(journaled.file)
        if not file.is_file():
            raise UserError(
                f"reference path file not found: {file} (where {participant}'s study found "
                f"path.csv_file={journaled.typed}): put it back there, or give where it is "
                "now as path.csv_file=/full/path/to/file.csv")
    else:
        file = locate(cfg.csv_file, folders)
    sha = file_sha256(file)
    if (journaled is not None and str(file) == journaled.file and sha != journaled.sha256
            and not accept_change):
        raise UserError(
            f"reference path {file} changed since {participant}'s study began (sha256 "
            f"{journaled.sha256[:12]}… journaled, now {sha[:12]}…): restore it, or add "
            "accept_config_change=true to go on with it as it is now (journaled)")
    return PathFile(cfg.csv_file, str(file), sha)
