"""Read recordings back: a trial's samples as numpy arrays, and the events, costs and
optimiser states of a participant, from finished files and from killed ones alike.

A finished file is read through its summary with the mcap library's seeking reader. A
file without a summary (the session was killed) is read linearly up to the first record
that is incomplete; chunks are CRC-checked, so what is returned is what was written.
Messages are decoded from their schema alone: JSON, then every property the schema marks
with ``x-dtype`` becomes a numpy array (from base64 bytes or from a list of numbers).
"""

from __future__ import annotations

import base64
import itertools
import json
import re
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, MessageIndex, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary

from hilo_protocol.config.schema import CostLegs
from hilo_protocol.core_types import LEGS, SampleBlock
from hilo_protocol.cost import CostWeights, Normalisation, TrialCost
from hilo_protocol.recording import joint_sample
from hilo_protocol.recording.schemas import QUANTITIES, SAMPLE_COLUMNS, Topic, joint_columns
from hilo_protocol.scoring import score_trial
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.folder import ParticipantFolder

_MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
_NAME = re.compile(r"d(\d+)-session(\d+)(?:\.(\d+))?\.mcap$")


class RecordingNotFound(LookupError):
    """No recording holds the step (or attempt) asked for."""


@dataclass(frozen=True)
class RecordedMessage:
    """One decoded message of a recording."""

    topic: str
    log_time_ns: int
    data: dict[str, Any]
    path: Path


def decode(schema: dict[str, Any], data: bytes) -> dict[str, Any]:
    """Decode a message from its bytes and its schema alone (as :meth:`Recording.schemas`
    gives it: a JSON schema, or ``{"encoding": "ros2msg", ...}`` for ``/joint_samples``)."""
    if schema.get("encoding") == "ros2msg":
        if schema.get("title") != joint_sample.SCHEMA_NAME:
            raise ValueError(f"unknown ros2msg schema {schema.get('title')!r}")
        return joint_sample.decode_message(data)
    message = json.loads(data)
    for name, prop in schema.get("properties", {}).items():
        dtype = prop.get("x-dtype")
        if dtype is None or name not in message:
            continue
        value = message[name]
        if prop.get("contentEncoding") == "base64":
            message[name] = np.frombuffer(base64.b64decode(value), dtype=dtype)
        else:
            message[name] = np.array([np.nan if v is None else v for v in value], dtype=dtype)
    return message


class Recording:
    """One MCAP file of a session, finished (with summary) or not."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._summary = _read_summary(self.path)
        #: After a linear read: True if it stopped at an incomplete record (None: not read).
        self.truncated: bool | None = None

    @property
    def complete(self) -> bool:
        """True if the file was closed cleanly (it has its summary and index)."""
        return self._summary is not None

    def schemas(self) -> dict[str, dict[str, Any]]:
        """Topic → JSON schema (from the summary, or from a linear read)."""
        if self._summary is not None:
            return {c.topic: _schema(self._summary.schemas[c.schema_id])
                    for c in self._summary.channels.values()}
        found: dict[str, dict[str, Any]] = {}
        for schema, channel, _ in self._linear(None, with_messages=False):
            found.setdefault(channel.topic, _schema(schema))
        return found

    def messages(self, topics: Iterable[str] | None = None, *, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[RecordedMessage]:
        """Decoded messages of ``topics`` (all if None), optionally in ``[start, end]``."""
        wanted = None if topics is None else {str(t) for t in topics}
        schemas: dict[int, dict[str, Any]] = {}
        for schema, channel, message in self._raw(wanted, start_ns, end_ns):
            if schema.id not in schemas:
                schemas[schema.id] = _schema(schema)
            yield RecordedMessage(channel.topic, message.log_time,
                                  decode(schemas[schema.id], message.data), self.path)

    def config(self) -> dict[str, Any] | None:
        """The ``/config`` message (participant, study, day, yaml, config)."""
        return next((m.data for m in self.messages([Topic.CONFIG])), None)

    def _raw(self, topics: set[str] | None, start_ns: int | None, end_ns: int | None
             ) -> Iterator[tuple[Schema, Channel, Message]]:
        if self._summary is None:
            for schema, channel, message in self._linear(topics, True, start_ns, end_ns):
                assert message is not None  # with_messages=True: every record is a message
                if start_ns is not None and message.log_time < start_ns:
                    continue
                if end_ns is not None and message.log_time > end_ns:
                    continue
                yield schema, channel, message
            return
        with open(self.path, "rb") as fh:
            reader = SeekingReader(fh)
            reader._summary = self._summary  # already read and checked
            for found, channel, message in reader.iter_messages(
                    topics=topics, starting_at=start_ns,
                    ending_at=end_ns, log_time_order=True):
                assert found is not None
                yield found, channel, message

    def _linear(self, topics: set[str] | None, with_messages: bool = True,
                start_ns: int | None = None, end_ns: int | None = None
                ) -> Iterator[tuple[Schema, Channel, Message | None]]:
        """Every record in file order, stopping quietly at a torn or missing tail.

        A chunk that holds nothing but messages of one channel (the chunks of
        ``/joint_samples``: its message index proves it) is not even decompressed when
        that channel or its time span is not asked for."""
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        self.truncated = False
        chunk: Chunk | None = None
        indexes: list[MessageIndex] = []

        def wanted(chunk: Chunk, indexes: list[MessageIndex]) -> bool:
            if not _messages_only(chunk, indexes):
                return True
            channel = channels.get(indexes[0].channel_id)
            if channel is None:
                return True
            if not with_messages or (topics is not None and channel.topic not in topics):
                return False
            return not ((start_ns is not None and chunk.message_end_time < start_ns) or
                        (end_ns is not None and chunk.message_start_time > end_ns))

        def records(record: Any) -> Iterator[tuple[Schema, Channel, Message | None]]:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
                if not with_messages and record.schema_id in schemas:
                    yield schemas[record.schema_id], record, None
            elif isinstance(record, Message) and with_messages:
                channel = channels[record.channel_id]
                if topics is None or channel.topic in topics:
                    yield schemas[channel.schema_id], channel, record

        def unpack(chunk: Chunk, indexes: list[MessageIndex]
                   ) -> Iterator[tuple[Schema, Channel, Message | None]]:
            if wanted(chunk, indexes):
                for inner in breakup_chunk(chunk, validate_crc=True):
                    yield from records(inner)

        with open(self.path, "rb") as fh:
            try:
                for record in StreamReader(fh, emit_chunks=True, validate_crcs=True).records:
                    if isinstance(record, MessageIndex) and chunk is not None:
                        indexes.append(record)
                        continue
                    if chunk is not None:
                        done, chunk = chunk, None  # not retried below if it fails
                        yield from unpack(done, indexes)
                        indexes = []
                    if isinstance(record, Chunk):
                        chunk = record
                    else:
                        yield from records(record)
                if chunk is not None:
                    done, chunk = chunk, None
                    yield from unpack(done, indexes)
            except Exception:  # any error past the last whole record is the torn tail
                self.truncated = True
                if chunk is not None:  # whole, but its message index was cut off
                    try:
                        inner = breakup_chunk(chunk, validate_crc=True)
                    except Exception:
                        inner = []
                    for one in inner:
                        yield from records(one)


def _messages_only(chunk: Chunk, indexes: list[MessageIndex]) -> bool:
    """True if the chunk holds nothing but equal-sized messages of one channel: its one
    message index has records evenly spaced from offset 0 that fill the chunk."""
    if len(indexes) != 1 or len(indexes[0].records) < 2:
        return False
    offsets = [offset for _, offset in indexes[0].records]
    stride = offsets[1] - offsets[0]
    n = len(offsets)
    return (offsets[0] == 0 and stride > 0 and n * stride == chunk.uncompressed_size
            and all(b - a == stride for a, b in itertools.pairwise(offsets)))


def _schema(record: Schema) -> dict[str, Any]:
    """A schema record as a dict: the JSON schema, or the ``ros2msg`` definition."""
    if record.encoding == "ros2msg":
        return {"title": record.name, "encoding": "ros2msg", "definition": record.data.decode()}
    return json.loads(record.data)


def _read_summary(path: Path) -> Summary | None:
    """The summary of a cleanly closed file, or None (killed while writing)."""
    with open(path, "rb") as fh:
        fh.seek(0, 2)
        if fh.tell() < 2 * len(_MAGIC):
            return None
        fh.seek(-len(_MAGIC), 2)
        if fh.read(len(_MAGIC)) != _MAGIC:
            return None
        fh.seek(0)
        try:
            summary = SeekingReader(fh).get_summary()
        except Exception:  # an unreadable footer means there is no summary
            return None
    if summary is None or not summary.chunk_indexes:
        return None
    return summary


# -- the participant's recordings ------------------------------------------------------
def _recordings_dir(source: ParticipantFolder | Path | str) -> Path:
    if isinstance(source, ParticipantFolder):
        return source.recordings
    path = Path(source)
    return path / "recordings" if (path / "recordings").is_dir() else path


def list_recordings(source: ParticipantFolder | Path | str) -> list[Path]:
    """Every recording of a participant (folder, its ``recordings/``, or one file),
    in session order."""
    path = Path(source) if not isinstance(source, ParticipantFolder) else source.recordings
    if path.is_file():
        return [path]
    folder = _recordings_dir(source)
    if not folder.is_dir():
        return []

    def key(p: Path) -> tuple[int, int, int, str]:
        m = _NAME.search(p.name)
        if m is None:
            return (1 << 30, 0, 0, p.name)
        return (int(m.group(1)), int(m.group(2)), int(m.group(3) or 0), p.name)

    return sorted(folder.glob("*.mcap"), key=key)


def iter_topic(source: ParticipantFolder | Path | str, topic: str | Topic
               ) -> Iterator[RecordedMessage]:
    """Every message of ``topic`` across a participant's recordings, in session order."""
    for path in list_recordings(source):
        yield from Recording(path).messages([str(topic)])


def iter_events(source: ParticipantFolder | Path | str) -> Iterator[RecordedMessage]:
    """Every recorded engine event (``/events``)."""
    return iter_topic(source, Topic.EVENTS)


def iter_costs(source: ParticipantFolder | Path | str) -> Iterator[RecordedMessage]:
    """The cost of every completed trial (``/costs``)."""
    return iter_topic(source, Topic.COSTS)


def iter_optimizer_states(source: ParticipantFolder | Path | str
                          ) -> Iterator[RecordedMessage]:
    """The optimiser after every told generation (``/optimizer``)."""
    return iter_topic(source, Topic.OPTIMIZER)


# -- a trial's samples -----------------------------------------------------------------
@dataclass
class TrialSamples:
    """The recorded samples of one attempt of a trial step, as numpy arrays."""

    step: str
    attempt: int
    status: str  # "completed", "aborted" or "incomplete" (the recording stops mid-trial)
    path: Path
    time_s: np.ndarray  # (N,) seconds since the trial started
    log_time_ns: np.ndarray  # (N,) int64, each sample on the session timeline
    angle: np.ndarray  # (N, 2, 2) [leg][joint] rad
    reference: np.ndarray  # (N, 2, 2) rad
    tracking_error: np.ndarray  # (N, 2, 2) rad
    torque: np.ndarray  # (N, 2, 2) Nm
    phase: np.ndarray  # (N,)
    stiffness: np.ndarray | None = None  # (2, 2) applied (completed) or commanded
    damping: np.ndarray | None = None  # (2, 2) applied, completed trials only
    cost: dict[str, float] | None = None  # the cost journaled for a completed trial
    discard_s: float = 0.0
    n_samples_expected: int | None = None
    reason: str | None = None
    config: dict[str, Any] | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def complete(self) -> bool:
        """True for a completed trial whose every sample is in the recording."""
        return self.status == "completed" and (
            self.n_samples_expected is None or len(self) == self.n_samples_expected)

    def to_block(self) -> SampleBlock:
        """The samples as the engine's :class:`SampleBlock`."""
        return SampleBlock(time_s=self.time_s, angle=self.angle, reference=self.reference,
                           tracking_error=self.tracking_error, torque=self.torque,
                           phase=self.phase)

    def to_dict(self) -> dict[str, np.ndarray]:
        """1-D columns (the ``/joints`` names plus ``log_time_ns``): ``pandas.DataFrame(...)``."""
        out: dict[str, np.ndarray] = {"time_s": self.time_s, "log_time_ns": self.log_time_ns,
                                      "phase": self.phase}
        for quantity in QUANTITIES:
            values = getattr(self, quantity).reshape(len(self), 4)
            for k, name in enumerate(joint_columns(quantity)):
                out[name] = values[:, k]
        return out

    def to_records(self) -> np.ndarray:
        """The columns as one numpy structured array (``pandas.DataFrame.from_records``)."""
        columns = self.to_dict()
        records = np.empty(len(self), dtype=[(k, v.dtype) for k, v in columns.items()])
        for k, v in columns.items():
            records[k] = v
        return records

    def recompute_cost(self, config: dict[str, Any] | None = None) -> TrialCost:
        """Eq. 1 from these samples, with the weights of ``config`` (default: the
        recorded session config) and the applied stiffness."""
        cfg = config if config is not None else self.config
        if cfg is None or self.stiffness is None:
            raise ValueError(f"{self.step}: no config or applied stiffness to score with")
        c = cfg["cost"]
        weights = CostWeights(
            w_effort=c["w_effort"], w_tracking=c["w_tracking"], w_stiffness=c["w_stiffness"],
            j_effort_nm=c["j_effort_nm"], j_tracking_deg=c["j_tracking_deg"],
            j_stiffness_nm_per_rad=c["j_stiffness_nm_per_rad"],
            normalisation=Normalisation(c["normalisation"]))
        trained = LEGS.index(str(cfg["participant"]["trained_leg"]))
        return score_trial(self.to_block(), self.stiffness, self.discard_s, trained,
                           CostLegs(c["legs"]), weights)


@dataclass
class _AttemptInfo:
    path: Path
    start_ns: int
    end_ns: int | None = None
    status: str = "incomplete"
    ended: dict[str, Any] = field(default_factory=dict)
    started: dict[str, Any] = field(default_factory=dict)


def _attempts(paths: list[Path], step_id: str) -> dict[int, _AttemptInfo]:
    """Attempt → where it was recorded and how it ended, from every ``/steps`` topic."""
    found: dict[int, _AttemptInfo] = {}
    for path in paths:
        for m in Recording(path).messages([Topic.STEPS]):
            d = m.data
            if d["step"] != step_id or d["kind"] != "trial":
                for info in found.values():  # the next step bounds an attempt left open
                    if info.path == path and info.end_ns is None and d["status"] == "started":
                        info.end_ns = m.log_time_ns
                continue
            attempt = int(d["attempt"] or 0)
            if d["status"] == "started":
                found[attempt] = _AttemptInfo(path, m.log_time_ns, started=d)
            elif attempt in found:
                info = found[attempt]
                info.status, info.ended = d["status"], d
                if info.path == path:
                    info.end_ns = m.log_time_ns
    return found


def _journal_completion(source: ParticipantFolder | Path | str, step_id: str,
                        attempt: int) -> dict[str, Any] | None:
    """The journal's ``trial_completed`` of an attempt whose recording missed the event."""
    from hilo_protocol.storage.journal import read_journal

    root = source.root if isinstance(source, ParticipantFolder) else Path(source)
    journal = root / "journal.jsonl"
    if not journal.is_file():
        return None
    for e in read_journal(journal).events:
        if e["event"] == EventName.trial_completed and e["step"] == step_id and \
                e.get("attempt", 1) == attempt:
            return e
    return None


def load_trial(source: ParticipantFolder | Path | str, step_id: str,
               attempt: int | None = None) -> TrialSamples:
    """The samples of ``step_id``: its completed attempt (or, if none completed, its
    latest), or the ``attempt`` asked for; searched across every session's recording."""
    paths = list_recordings(source)
    found = _attempts(paths, step_id)
    if not found:
        raise RecordingNotFound(f"no recording of step {step_id!r} in {source}")
    if attempt is None:
        done = [a for a, i in found.items() if i.status == "completed"]
        attempt = max(done) if done else max(found)
    if attempt not in found:
        raise RecordingNotFound(f"step {step_id!r} has no recorded attempt {attempt} "
                                f"(recorded: {sorted(found)})")
    info = found[attempt]
    if info.status == "incomplete":
        journaled = _journal_completion(source, step_id, attempt)
        if journaled is not None:
            info.status, info.ended = "completed", journaled
    return _assemble(info, step_id, attempt)


def _assemble(info: _AttemptInfo, step_id: str, attempt: int) -> TrialSamples:
    recording = Recording(info.path)
    columns: dict[str, list[np.ndarray]] = {c: [] for c in SAMPLE_COLUMNS}
    log_times: list[np.ndarray] = []
    # a /joint_samples message of this attempt ends with its attempt, the id's length and id
    step = step_id.encode()
    suffix = struct.pack("<II", attempt, len(step) + 1) + step + b"\0"
    per_sample: list[bytes] = []
    per_sample_ns: list[int] = []
    schemas: dict[int, dict[str, Any]] = {}
    for schema, channel, message in recording._raw({Topic.JOINTS, Topic.JOINT_SAMPLES},
                                                   info.start_ns, info.end_ns):
        if channel.topic == Topic.JOINT_SAMPLES:
            if message.data.endswith(suffix):
                per_sample.append(message.data)
                per_sample_ns.append(message.log_time)
            continue
        if schema.id not in schemas:
            schemas[schema.id] = _schema(schema)
        d = decode(schemas[schema.id], message.data)  # a /joints block (format version 1)
        if d["step"] != step_id or d["attempt"] != attempt:
            continue
        for c in SAMPLE_COLUMNS:
            columns[c].append(np.asarray(d[c], dtype=float))
        log_times.append(int(d["t0_ns"]) + np.round(columns["time_s"][-1] * 1e9).astype(
            np.int64))
    if per_sample:
        decoded = joint_sample.decode_messages(per_sample)
        for c in SAMPLE_COLUMNS:
            columns[c].append(decoded[c])
        log_times.append(np.asarray(per_sample_ns, dtype=np.int64))
    col = {c: np.concatenate(v) if v else np.zeros(0) for c, v in columns.items()}
    n = col["time_s"].shape[0]

    def joints(quantity: str) -> np.ndarray:
        return np.stack([col[c] for c in joint_columns(quantity)], axis=1).reshape(n, 2, 2)

    ended = info.ended if info.status == "completed" else {}
    stiffness = ended.get("stiffness") or info.started.get("stiffness")
    damping = ended.get("damping")
    log_time_ns = np.concatenate(log_times) if log_times else np.zeros(0, dtype=np.int64)
    return TrialSamples(
        step=step_id, attempt=attempt, status=info.status, path=info.path,
        time_s=col["time_s"], log_time_ns=log_time_ns,
        angle=joints("angle"), reference=joints("reference"),
        tracking_error=joints("tracking_error"), torque=joints("torque"), phase=col["phase"],
        stiffness=None if stiffness is None else np.asarray(stiffness, dtype=float),
        damping=None if damping is None else np.asarray(damping, dtype=float),
        cost=ended.get("cost"), discard_s=float(info.started.get("discard_s") or
                                                 ended.get("discard_s") or 0.0),
        n_samples_expected=ended.get("n_samples") if info.status != "incomplete" else None,
        reason=info.ended.get("reason"), config=(recording.config() or {}).get("config"))
