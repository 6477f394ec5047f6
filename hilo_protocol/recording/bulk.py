"""Many equal-sized messages of one channel written as one MCAP chunk, built with numpy.

The mcap library's :class:`~mcap.writer.Writer` costs ~10 µs a message in Python; a
recording of every joint sample (100 a second) cannot afford that and keep the simulator
at 2000× real time. The records of a chunk of fixed-size messages are regular, so
:class:`BulkWriter` lays out the chunk's Message records, its MessageIndex and its
ChunkIndex in a few numpy operations, and hands the index and the statistics to the
library's writer, which writes everything else (header, schemas, channels, the other
topics, summary, footer) as usual. The file is a standard MCAP file: the chunk is CRC'd
and compressed like the library's own, and every reader sees one message per sample.
"""

from __future__ import annotations

import functools
import struct
import zlib
from typing import Any

import numpy as np
from mcap.opcode import Opcode
from mcap.records import ChunkIndex
from mcap.writer import CompressionType, Writer

try:
    import lz4.frame as _lz4
except ImportError:  # pragma: no cover - mcap's lz4 is optional there too
    _lz4 = None
try:
    import zstandard as _zstd
except ImportError:  # pragma: no cover
    _zstd = None  # type: ignore[assignment]  # optional, as in mcap: checked before each use

_MESSAGE, _MESSAGE_INDEX, _CHUNK = Opcode.MESSAGE, Opcode.MESSAGE_INDEX, Opcode.CHUNK
#: Message record up to its data: opcode, length, channel, sequence, log and publish time.
_MESSAGE_HEAD = np.dtype([("op", "u1"), ("length", "<u8"), ("channel", "<u2"),
                          ("sequence", "<u4"), ("log_time", "<u8"), ("publish_time", "<u8")])
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel, byte length of the entries
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # ..., start, end, size, CRC, compression's length
_U64 = struct.Struct("<Q")
#: lz4's fast mode for the chunks of samples (a negative level is lz4's "acceleration"):
#: faster than the default level for a few percent more bytes; any lz4 reader
#: decompresses it (``bench/bench_recording.py`` compares it with level 0).
LZ4_LEVEL = -4


@functools.lru_cache(maxsize=64)
def _record_dtype(size: int) -> np.dtype:
    """A Message record whose data is ``size`` bytes, packed."""
    return np.dtype([("head", _MESSAGE_HEAD), ("data", "u1", size)])


_OFFSETS: dict[int, np.ndarray] = {}


def _offsets(n: int, itemsize: int) -> np.ndarray:
    """``0, itemsize, 2·itemsize, …`` (n of them): where each record starts in the chunk."""
    cached = _OFFSETS.get(itemsize)
    if cached is None or cached.size < n:
        cached = _OFFSETS[itemsize] = np.arange(max(n, 128), dtype="<u8") * itemsize
    return cached[:n]


class BulkWriter(Writer):
    """The mcap library's writer, plus :meth:`add_messages` for fixed-size messages."""

    # the library's private data CRC, kept by :meth:`_bulk_data` (Writer.__init__ sets both)
    _Writer__enable_data_crcs: bool
    _Writer__data_section_crc: int

    def __init__(self, output: Any, *, compression: CompressionType, **options: Any) -> None:
        super().__init__(output, compression=compression, **options)
        self._bulk_compression = compression
        self._bulk_stream = output

    def add_messages(self, channel_id: int, log_times: np.ndarray, payloads: np.ndarray
                     ) -> None:
        """Write one chunk of messages on ``channel_id``: ``payloads[i]`` (a row of a 2-D
        uint8 array, all of one length) at ``log_times[i]`` (ns, as log and publish time).

        Whatever the library's writer has buffered is written first, so the file's
        records stay in call order."""
        n = int(payloads.shape[0])
        if n == 0:
            return
        times = np.asarray(log_times, dtype="<u8")
        size = int(payloads.shape[1])
        records = np.empty(n, dtype=_record_dtype(size))
        head = records["head"]
        head["op"] = _MESSAGE
        head["length"] = _MESSAGE_HEAD.itemsize - 9 + size
        head["channel"] = channel_id
        head["sequence"] = 0
        head["log_time"] = times
        head["publish_time"] = times
        records["data"] = payloads
        chunk_data = records.view("u1").data  # bytes, whatever the compression
        start, end = int(times.min()), int(times.max())

        index = np.empty((n, 2), dtype="<u8")
        index[:, 0] = times
        index[:, 1] = _offsets(n, records.dtype.itemsize)
        message_index = _INDEX_HEAD.pack(_MESSAGE_INDEX, 6 + index.nbytes, channel_id,
                                         index.nbytes) + index.tobytes()

        compression, compressed = self._compress(chunk_data)
        name = compression.encode()
        chunk = b"".join((_CHUNK_HEAD.pack(
            _CHUNK, 8 * 3 + 4 + 4 + len(name) + 8 + len(compressed), start, end,
            records.nbytes, zlib.crc32(chunk_data), len(name)), name,
            _U64.pack(len(compressed)), compressed))

        self.flush()  # the library's chunk in progress and its buffer go first
        builder = self._Writer__chunk_builder  # type: ignore[attr-defined]
        if builder is not None and builder.num_messages == 0 and builder.count:
            # schemas and channels registered since the last message: the library keeps
            # them for its next chunk, but a streaming reader needs them before this one
            self._bulk_data(builder.end())
            builder.reset()
        chunk_offset = self._bulk_stream.tell()
        self._bulk_data(chunk + message_index)
        self._Writer__chunk_indices.append(ChunkIndex(  # type: ignore[attr-defined]
            message_start_time=start, message_end_time=end,
            chunk_start_offset=chunk_offset, chunk_length=len(chunk),
            message_index_offsets={channel_id: chunk_offset + len(chunk)},
            message_index_length=len(message_index), compression=compression,
            compressed_size=len(compressed), uncompressed_size=records.nbytes))
        stats = self._Writer__statistics  # type: ignore[attr-defined]
        stats.message_start_time = start if stats.message_count == 0 else min(
            start, stats.message_start_time)
        stats.message_end_time = max(end, stats.message_end_time)
        stats.channel_message_counts[channel_id] += n
        stats.message_count += n
        stats.chunk_count += 1

    def _bulk_data(self, data: bytes) -> None:
        """Append ``data`` to the data section (keeping the library's data CRC)."""
        if self._Writer__enable_data_crcs:
            self._Writer__data_section_crc = zlib.crc32(data, self._Writer__data_section_crc)
        self._bulk_stream.write(data)
        self._bulk_stream.flush()

    def _compress(self, data: bytes | memoryview) -> tuple[str, bytes | memoryview]:
        if self._bulk_compression == CompressionType.LZ4 and _lz4 is not None:
            return "lz4", _lz4.compress(data, compression_level=LZ4_LEVEL)
        if self._bulk_compression == CompressionType.ZSTD and _zstd is not None:
            return "zstd", _zstd.compress(data)
        return "", data
