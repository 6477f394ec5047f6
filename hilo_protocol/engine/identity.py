"""Whose journal is this: the participant and study a journal was written for.

Every ``session_started`` event journals the flat optimisation settings, among them
``participant.id`` and ``protocol.name`` (the study). A journal found in a participant's
folder that names another participant or study was copied or moved there; continuing
would mix two people's data, so it is refused before anything is written, whatever the
flags (it is not a "configuration change" that ``accept_config_change`` could accept).
"""

from __future__ import annotations

from pathlib import Path

from hilo_protocol.errors import UserError
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import Event

#: The keys of ``session_started.settings`` that name the journal's owner.
PARTICIPANT_KEY = "participant.id"
STUDY_KEY = "protocol.name"


class ForeignJournal(UserError):
    """The journal in a participant's folder belongs to another participant or study."""


def journal_owners(events: list[Event]) -> list[tuple[str | None, str | None]]:
    """``(participant, study)`` as each session of the journal recorded it, in order.

    ``None`` where a session did not record the key (nothing to compare with).
    """
    owners = []
    for event in events:
        if event.get("event") == EventName.session_started:
            settings = event.get("settings") or {}
            owners.append((settings.get(PARTICIPANT_KEY), settings.get(STUDY_KEY)))
    return owners


def check_journal_owner(events: list[Event], participant: str, study: str,
                        journal: Path) -> None:
    """Raise :class:`ForeignJournal` (one line) if a session of ``events`` names another
    participant or study than ``participant`` of ``study``."""
    for owner, owner_study in journal_owners(events):
        if owner not in (None, participant) or owner_study not in (None, study):
            raise ForeignJournal(
                f"journal {journal} belongs to participant {owner} of study {owner_study}, "
                f"not to {participant} of study {study} as asked — it was copied or moved "
                "from another participant's folder; no option overrides this: put "
                f"{participant}'s own journal back, or move this folder aside")
