"""The participant's journal: append-only JSON lines, the source of truth for resume.

Every event is one line ``{"seq": n, "event": ..., "time": ..., ..., "crc": c}`` where
``crc`` is the CRC-32 of the line's JSON without it (keys sorted, compact). Each append
is flushed and fsync'd before :meth:`Journal.append` returns. On reading, a torn last line
(a power cut mid-write) is reported and ignored; any other unreadable line, a checksum
mismatch or a gap in ``seq`` raises :class:`JournalCorrupt` naming the line.

A journal that cannot be read or written (full disk, read-only mount, no permission) is
a :class:`~hilo_protocol.errors.StorageError`. An append that fails leaves the journal
as it was before it (the partial line is cut off again where possible, else it is a torn
last line) and the journal refuses every later append: nothing after a lost event.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hilo_protocol.errors import StorageError, UserError, storage_errors
from hilo_protocol.storage.atomic import critical_section, fsync_dir
from hilo_protocol.storage.crash import crashpoint
from hilo_protocol.storage.events import JournalEvent, JournalEventError, decode

log = logging.getLogger(__name__)

Event = dict[str, Any]


class JournalCorrupt(UserError):
    """A journal line other than a torn last one cannot be trusted."""


def _canonical(record: Event) -> bytes:
    return json.dumps(record, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def encode_event(record: Event) -> bytes:
    """The journal line (with checksum and newline) of ``record``."""
    body = {k: v for k, v in record.items() if k != "crc"}
    return _canonical({**body, "crc": zlib.crc32(_canonical(body))}) + b"\n"


@dataclass
class JournalRead:
    """The events of a journal, and where its valid part ends."""

    events: list[Event]
    valid_bytes: int
    torn_tail: bytes


def read_journal(path: Path) -> JournalRead:
    """Read and verify every event; tolerate only a torn last line."""
    path = Path(path)
    with storage_errors(path, "read"):
        if not path.exists():
            return JournalRead([], 0, b"")
        data = path.read_bytes()
    events: list[Event] = []
    offset = 0
    lines = data.split(b"\n")
    for number, raw in enumerate(lines, start=1):
        is_last = number == len(lines)
        if is_last:  # bytes after the final newline: empty, or a torn write
            if raw:
                log.warning("%s: ignoring a torn last line (%d bytes)", path, len(raw))
            return JournalRead(events, offset, raw)
        event = _verify_line(path, number, raw, len(events) + 1, is_last=False)
        events.append(event)
        offset += len(raw) + 1
    return JournalRead(events, offset, b"")  # pragma: no cover - split always yields a tail


def _verify_line(path: Path, number: int, raw: bytes, expected_seq: int, is_last: bool
                 ) -> Event:
    where = f"journal {path}, line {number}"
    try:
        event = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise JournalCorrupt(f"{where}: not valid JSON — the journal is corrupted; "
                             "restore it from a backup or move it aside") from None
    if not isinstance(event, dict) or "crc" not in event:
        raise JournalCorrupt(f"{where}: not a journal event (no checksum)")
    body = {k: v for k, v in event.items() if k != "crc"}
    if zlib.crc32(_canonical(body)) != event["crc"]:
        raise JournalCorrupt(f"{where}: checksum mismatch — the line was altered or damaged")
    if event.get("seq") != expected_seq:
        raise JournalCorrupt(f"{where}: sequence number {event.get('seq')} where "
                             f"{expected_seq} was expected — events are missing or repeated")
    return body


def check_events(events: list[Event], path: Path) -> None:
    """Raise :class:`JournalCorrupt` naming the line if an event is not one this release
    reads (:func:`~hilo_protocol.storage.events.decode`): an unknown ``event`` or a field
    its lines always carry missing. Resume checks this before it relies on any event."""
    for number, record in enumerate(events, start=1):
        try:
            decode(record)
        except JournalEventError as error:
            raise JournalCorrupt(
                f"journal {path}, line {number}: {error} — it was written by another "
                "release of hilo-protocol, or edited; resume it with the release that wrote "
                "it, or move the participant's folder aside") from None


class Journal:
    """An open journal for appending (after reading what is already there)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        found = read_journal(self.path)
        self.events: list[Event] = found.events
        self._failure: StorageError | None = None
        #: (seq, ``time.monotonic()``) of the last append, read with its ``time``: the
        #: event's own moment to below the journal's second (the LSL markers use it).
        self.last_clock: tuple[int, float] | None = None
        with storage_errors(self.path):
            if found.torn_tail:
                self._set_aside_torn_tail(found)
            self._fh = open(self.path, "ab")  # noqa: SIM115 - lives as long as the journal
            self._valid_bytes = self._fh.tell()  # where the last whole event ends
            fsync_dir(self.path.parent)

    def _set_aside_torn_tail(self, found: JournalRead) -> None:
        aside = self.path.with_name(f"{self.path.name}.torn-{int(time.time())}")
        aside.write_bytes(found.torn_tail)
        with open(self.path, "r+b") as fh:
            fh.truncate(found.valid_bytes)
            fh.flush()
            os.fsync(fh.fileno())
        log.warning("journal %s: a torn last line was kept aside in %s", self.path, aside.name)

    @property
    def next_seq(self) -> int:
        """Sequence number the next event will get."""
        return len(self.events) + 1

    def append_event(self, event: JournalEvent) -> Event:
        """Write one typed event (:mod:`~hilo_protocol.storage.events`) durably, as
        :meth:`append` does, and return its record."""
        return self.append(event.kind, **event.fields())

    def append(self, event: str, **fields: Any) -> Event:
        """Write one event durably (flushed and fsync'd) and return it.

        ``event`` is its name, an :class:`~hilo_protocol.storage.events.EventName` (kept
        as the plain string it is on disk, so a record read back is equal and alike).
        """
        now = time.time()
        self.last_clock = (self.next_seq, time.monotonic())  # the instant of ``time``
        record: Event = {"seq": self.next_seq, "event": str(event),
                         "time": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(now)),
                         **fields}
        line = encode_event(record)
        half = len(line) // 2
        with critical_section():
            if self._failure is not None:
                raise self._failure
            try:
                self._fh.write(line[:half])
                self._fh.flush()
                crashpoint("journal.mid_write")
                self._fh.write(line[half:])
                self._fh.flush()
                os.fsync(self._fh.fileno())
            except OSError as exc:
                raise self._failed(exc) from exc
            self._valid_bytes += len(line)
            self.events.append(record)
        crashpoint(f"journal.after.{event}")
        return record

    def _failed(self, exc: OSError) -> StorageError:
        """Close the file and cut off what reached it of the failed line; refuse from now."""
        self._failure = StorageError.from_os_error(self.path, exc)
        with contextlib.suppress(OSError):  # its buffer may hold part of the line
            self._fh.close()
        try:
            os.truncate(self.path, self._valid_bytes)  # needs no space
        except OSError:
            log.debug("journal %s: could not cut off the failed line", self.path)
        return self._failure

    @property
    def failed(self) -> StorageError | None:
        """The error that stopped appends, if one did."""
        return self._failure

    def close(self) -> None:
        """Close the file (every event is already durable)."""
        if not self._fh.closed:
            with storage_errors(self.path):
                self._fh.close()
