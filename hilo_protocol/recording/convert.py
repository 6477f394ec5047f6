"""Rewrite recordings of format version 1 (``/joints`` blocks) in the current format.

Format 1 held the joint samples as base64 columns of 1-s blocks, which Foxglove cannot
plot; the conversion writes every sample as its own ``/joint_samples`` message (CDR, log
time = the sample's time) and copies every other message as it is. The original file
is never changed: the converted one goes to another folder (``foxglove/`` beside the
participant's ``recordings/`` unless ``--out`` says otherwise), so the reader never sees
a session twice. A file of a killed session converts as far as it reads.

    python -m hilo_protocol.recording.convert data/hilo-gait-training/S1
    python -m hilo_protocol.recording.convert recordings/d1-session01.mcap --out /tmp/fox
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType

from hilo_protocol import __version__
from hilo_protocol.core_types import SampleBlock
from hilo_protocol.recording import joint_sample
from hilo_protocol.recording.bulk import BulkWriter
from hilo_protocol.recording.reader import Recording, _schema, decode, list_recordings
from hilo_protocol.recording.schemas import FORMAT_VERSION, QUANTITIES, Topic, joint_columns


def convert_file(source: Path, target: Path) -> int:
    """Write ``source`` (format 1) to ``target`` in the current format; the number of
    joint samples written."""
    recording = Recording(source)
    target.parent.mkdir(parents=True, exist_ok=True)
    samples = 0
    with open(target, "xb") as fh:
        writer = BulkWriter(fh, compression=CompressionType.LZ4, chunk_size=1024 * 1024)
        writer.start(library=f"hilo-protocol/{__version__} convert")
        channels: dict[str, int] = {}
        # every channel before the first message: a streaming reader must meet the
        # /joint_samples channel before the first chunk of samples
        _joint_samples_channel(writer, channels)
        stiffness = {(str(m.data["step"]), int(m.data["attempt"] or 0)): m.data["stiffness"]
                     for m in recording.messages([Topic.STEPS])
                     if m.data["kind"] == "trial" and m.data["status"] == "started"}
        decoded: dict[int, dict[str, Any]] = {}
        for schema, channel, message in recording._raw(None, None, None):
            topic = channel.topic
            if topic == Topic.JOINTS:
                if schema.id not in decoded:
                    decoded[schema.id] = _schema(schema)
                block = decode(decoded[schema.id], message.data)
                key = (str(block["step"]), int(block["attempt"]))
                samples += _write_block(writer, channels, block, stiffness.get(key))
                continue
            if topic not in channels:
                sid = writer.register_schema(schema.name, schema.encoding, schema.data)
                channels[topic] = writer.register_channel(topic, channel.message_encoding,
                                                          sid)
            data = message.data
            if topic == Topic.CONFIG:
                config = json.loads(data)
                writer.add_metadata("hilo_protocol", {
                    "participant": str(config.get("participant")),
                    "study": str(config.get("study")), "day": str(config.get("day")),
                    "format_version": str(FORMAT_VERSION), "sample_encoding": "cdr",
                    "version": __version__, "converted_from": source.name})
                config.update(format_version=FORMAT_VERSION, sample_encoding="cdr")
                data = json.dumps(config, separators=(",", ":"), allow_nan=False).encode()
            writer.add_message(channels[topic], message.log_time, data, message.publish_time)
        writer.finish()
    return samples


def _write_block(writer: BulkWriter, channels: dict[str, int], block: dict[str, Any],
                 stiffness: Any) -> int:
    """One ``/joints`` block as ``/joint_samples`` messages; how many."""
    n = int(block["n"])
    if n == 0:
        return 0

    def joints(quantity: str) -> np.ndarray:
        return np.stack([np.asarray(block[c], dtype=float) for c in joint_columns(quantity)],
                        axis=1).reshape(n, 2, 2)

    time_s = np.asarray(block["time_s"], dtype=float)
    samples = SampleBlock(time_s=time_s, phase=np.asarray(block["phase"], dtype=float),
                          **{q: joints(q) for q in QUANTITIES})
    payloads = joint_sample.encode_block(
        samples, str(block["step"]), int(block["attempt"]),
        None if stiffness is None else np.asarray(stiffness, dtype=float))
    log_times = int(block["t0_ns"]) + np.round(time_s * 1e9).astype(np.int64)
    writer.add_messages(channels[Topic.JOINT_SAMPLES], log_times, payloads)
    return n


def _joint_samples_channel(writer: BulkWriter, channels: dict[str, int]) -> None:
    sid = writer.register_schema(joint_sample.SCHEMA_NAME, "ros2msg",
                                 joint_sample.DEFINITION.encode())
    channels[Topic.JOINT_SAMPLES] = writer.register_channel(str(Topic.JOINT_SAMPLES), "cdr",
                                                            sid)


def _format(path: Path) -> int | None:
    """The recording's format version (None if it has no ``/config``)."""
    config = Recording(path).config()
    return None if config is None else int(config.get("format_version", 1))


def main(argv: list[str] | None = None) -> int:
    """The command line: convert every format-1 recording of a folder or one file."""
    parser = argparse.ArgumentParser(
        prog="python -m hilo_protocol.recording.convert",
        description="Rewrite recordings of format 1 (/joints blocks) with a message per "
                    "joint sample (/joint_samples), which Foxglove plots.")
    parser.add_argument("source", type=Path, help="a participant folder, its recordings/ "
                        "folder, or one .mcap file")
    parser.add_argument("--out", type=Path, default=None, help="folder for the converted "
                        "files (default: foxglove/ beside recordings/)")
    args = parser.parse_args(argv)
    paths = list_recordings(args.source) if args.source.exists() else []
    if not paths:
        print(f"no recordings (.mcap) in {args.source}", file=sys.stderr)
        return 2
    out = args.out or paths[0].parent.parent / "foxglove"
    for path in paths:
        version = _format(path)
        if version != 1:
            print(f"{path.name}: format {version}, nothing to convert")
            continue
        target = out / path.name
        if target.exists():
            print(f"{path.name}: {target} exists, left as it is")
            continue
        n = convert_file(path, target)
        print(f"{path.name}: {n} samples → {target}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
