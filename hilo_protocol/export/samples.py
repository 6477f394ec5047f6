"""Every joint sample of one recording in a single pass, grouped by trial attempt.

:func:`hilo_protocol.recording.load_trial` finds one attempt across a participant's files
(re-reading each file's summary and ``/steps`` every time), which costs about 1.6 s a
trial on a two-day participant: an export of 98 trials would spend minutes there. An
export wants every attempt of every file, so this reads each file once, front to back,
the way a killed file must be read anyway: chunk after chunk (CRC-checked), stopping at
a torn tail. A chunk of ``/joint_samples`` messages (equal-sized, as the recorder lays
them out) is decoded with numpy in one go; any other chunk record by record. A file of
format 1 (``/joints`` blocks) returns None and the caller uses ``load_trial``. The
tests check the result against ``load_trial``, sample for sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk, get_chunk_data_stream

from hilo_protocol.recording import joint_sample
from hilo_protocol.recording.schemas import Topic

#: A Message record up to its data (opcode, length, channel, sequence, log, publish time).
_HEAD = np.dtype([("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
                  ("log_time", "<u8"), ("publish_time", "<u8")])
_MESSAGE = 0x05


@dataclass
class AttemptSamples:
    """The float fields (``joint_sample.FLOAT_FIELDS`` order) and log times of one attempt."""

    values: list[np.ndarray] = field(default_factory=list)  # (n, 22) blocks
    log_time_ns: list[np.ndarray] = field(default_factory=list)

    def columns(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 22) values and (N,) int64 log times."""
        k = len(joint_sample.FLOAT_FIELDS)
        if not self.values:
            return np.zeros((0, k)), np.zeros(0, dtype=np.int64)
        return np.concatenate(self.values), np.concatenate(self.log_time_ns).astype(np.int64)


class _Pass:
    """The state of one pass over a file."""

    def __init__(self) -> None:
        self.topics: dict[int, str] = {}
        self.found: dict[tuple[str, int], AttemptSamples] = {}
        self.format_1 = False

    def channel(self, record: Channel) -> None:
        self.topics[record.id] = record.topic
        self.format_1 |= record.topic == Topic.JOINTS

    def message(self, record: Message) -> None:
        if self.topics.get(record.channel_id) != Topic.JOINT_SAMPLES:
            return
        d = joint_sample.decode_message(record.data)
        values = np.array([[d[f] for f in joint_sample.FLOAT_FIELDS]])
        self._add(d["step"], d["attempt"], values, np.array([record.log_time]))

    def _add(self, step: str, attempt: int, values: np.ndarray, times: np.ndarray) -> None:
        into = self.found.setdefault((step, int(attempt)), AttemptSamples())
        into.values.append(values)
        into.log_time_ns.append(times)

    def chunk(self, chunk: Chunk) -> None:
        stream, size = get_chunk_data_stream(chunk, validate_crc=True)
        data = stream.read(size)
        if not self._samples_chunk(data):
            for record in breakup_chunk(chunk, validate_crc=False):
                if isinstance(record, Channel):
                    self.channel(record)
                elif isinstance(record, Message):
                    self.message(record)

    def _samples_chunk(self, data: bytes) -> bool:
        """Decode ``data`` if it is nothing but equal-sized samples of one attempt."""
        if len(data) < _HEAD.itemsize or data[0] != _MESSAGE:
            return False
        length = int.from_bytes(data[1:9], "little")
        stride = 9 + length
        if len(data) % stride:
            return False
        raw = np.frombuffer(data, dtype="u1").reshape(-1, stride)
        head = raw[:, :_HEAD.itemsize].copy().view(_HEAD).reshape(-1)
        channel = int(head["channel"][0])
        if self.topics.get(channel) != Topic.JOINT_SAMPLES or not (
                np.all(head["op"] == _MESSAGE) and np.all(head["length"] == length)
                and np.all(head["channel"] == channel)):
            return False
        payload = raw[:, _HEAD.itemsize:]
        first = joint_sample.decode_message(payload[0].tobytes())
        dtype = joint_sample.message_dtype(first["step"])
        if dtype.itemsize != payload.shape[1]:
            return False
        tail = payload[:, 4 + 8 * len(joint_sample.FLOAT_FIELDS):]
        if not np.all(tail == tail[0]):  # one attempt of one step
            return False
        records = payload.copy().view(dtype).reshape(-1)
        self._add(first["step"], first["attempt"], records["values"].copy(),
                  head["log_time"].astype(np.int64))
        return True


def read_samples(path: Path) -> dict[tuple[str, int], AttemptSamples] | None:
    """(step, attempt) → its samples in ``path``, as far as the file reads; None for a
    file of format 1."""
    state = _Pass()
    with open(path, "rb") as fh:
        try:
            for record in StreamReader(fh, emit_chunks=True, validate_crcs=True).records:
                if isinstance(record, Chunk):
                    state.chunk(record)
                elif isinstance(record, Channel):
                    state.channel(record)
                elif isinstance(record, Message):
                    state.message(record)
        except Exception:  # any error past the last whole record is the torn tail
            pass
    return None if state.format_1 else state.found
