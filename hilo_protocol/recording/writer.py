"""The MCAP recorder: an engine observer that writes one file per session.

Joint samples go to ``/joint_samples``, one message per sample (CDR, see
:mod:`.joint_sample`), written a chunk at a time by :class:`.bulk.BulkWriter`.

Crash behaviour: the samples of a trial attempt are written as MCAP chunks, each ended and
handed to the OS at once, as is every event; the file is fsync'd when a trial or session
ends. A chunk is written once the buffered samples span ``message_span_s`` (1 s) *and* at
least ``pace_s`` (0.5 s) of wall time has passed since the last chunk of samples, or once
they span ``max_chunk_s`` (60 s), or when the attempt ends. At the device's pace (the lab,
``realtime=true``) that is a chunk per second of samples, so a ``kill -9`` loses at most
the last second of samples; a simulation faster than real time writes a chunk per 60 s
of samples or per attempt (a chunk per second cost it ~0.3 ms a second of samples), so
a ``kill -9`` there loses at most the unfinished attempt's samples, which the resume
walks again. A completed trial is never lost.
:meth:`Recorder.close` (also on Ctrl-C) writes the summary and index. A file without
them (a killed session) is still read by :mod:`hilo_protocol.recording.reader`, which
falls back to a linear read.

A write that fails (full disk, read-only mount) raises
:class:`~hilo_protocol.errors.StorageError` naming the file — never a device fault: the
session stops at once, and the file keeps every message written before the failure. The
recorder then writes nothing more (later events and :meth:`Recorder.close` only close it).

The session timeline (``log_time`` of every message, ns since the Unix epoch) starts at
the wall time the recorder opens and advances with the wall clock or with the protocol's
own durations, whichever is later: in the lab it is wall time; in a simulation faster
than real time it is the opening time plus simulated protocol time. A trial's samples
are at its start (the log time of ``trial_started``) plus each sample's ``time_s``: the
log time of a sample's message is its device time on that timeline.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY
from mcap.writer import CompressionType

from hilo_protocol import __version__
from hilo_protocol.core_types import SampleBlock
from hilo_protocol.day_plan import DayPlan, Step
from hilo_protocol.errors import StorageError, UserError, storage_errors
from hilo_protocol.recording import joint_sample
from hilo_protocol.recording.bulk import BulkWriter
from hilo_protocol.recording.schemas import (
    FORMAT_VERSION,
    RECORDED_TOPICS,
    Topic,
    schema_bytes,
    schema_for,
)
from hilo_protocol.storage.atomic import critical_section, fsync_dir
from hilo_protocol.storage.crash import crashpoint
from hilo_protocol.storage.events import EventName

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}
#: One encoder for every message (``json.dumps`` with options builds one per call).
_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
#: Write buffer of the file: a whole message's chunk fits, so each flush is one write.
_BUFFER_BYTES = 256 * 1024
_IDENTITY = ("generation", "bout", "candidate", "sampled", "condition", "round")
#: Wall seconds between chunks of samples faster than the device's pace (``pace_s``).
DEFAULT_PACE_S = 0.5
#: Environment variable that sets the session's ``pace_s``: ``0`` writes a chunk per
#: second of samples at any speed, as in the lab (what the crash tests of a simulated
#: session cut mid-trial).
PACE_ENV = "HILO_RECORDING_PACE_S"


def pace_from_env(environ: Mapping[str, str] = os.environ) -> float:
    """The recorder's ``pace_s`` for a session: :data:`PACE_ENV`, else the default."""
    text = environ.get(PACE_ENV, "").strip()
    if not text:
        return DEFAULT_PACE_S
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise UserError(f"{PACE_ENV}={text!r}: expected seconds >= 0 (0: a chunk per "
                        "second of samples at any speed)")
    return value


def recording_path(recordings: Path, day: int, session: int) -> Path:
    """``recordings/d{day}-session{NN}.mcap``, the file of one session."""
    return Path(recordings) / f"d{day}-session{session:02d}.mcap"


def _free_path(path: Path) -> Path:
    """``path``, or ``name.1.mcap``, ``name.2.mcap``… if it exists (never overwrite)."""
    candidate, k = path, 0
    while candidate.exists():
        k += 1
        candidate = path.with_name(f"{path.stem}.{k}{path.suffix}")
    return candidate


def _dumps(obj: Any) -> bytes:
    return _ENCODER.encode(obj).encode()


@dataclass
class _Attempt:
    """The trial attempt being recorded."""

    step: str
    attempt: int
    origin_ns: int
    stiffness: np.ndarray | None = None  # commanded at trial_started
    buffer: list[SampleBlock] = field(default_factory=list)
    buffered: int = 0
    per_message: int = 0  # samples in message_span_s, known once the sample period is
    per_chunk: int = 0  # samples in max_chunk_s
    end_ns: int = 0


class Recorder:
    """Records a session's events and samples to one MCAP file (an engine observer)."""

    def __init__(self, path: Path, *, config_yaml: str, plan: DayPlan, participant: str,
                 study: str, day: int, config: dict[str, Any] | None = None,
                 history: Iterable[dict[str, Any]] = (),
                 compression: str = "lz4", message_span_s: float = 1.0,
                 pace_s: float = DEFAULT_PACE_S, max_chunk_s: float = 60.0,
                 fsync: bool = True,
                 wall_ns: Callable[[], int] = time.time_ns,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        """Open a new file at ``path`` (or a free sibling name) and write the session's
        config and plan.

        ``config`` is the config as plain containers (``config.load.plain_config``), the
        ``/config`` message's ``config`` beside ``config_yaml``'s text; without it the
        text is parsed (~0.1 s). ``history`` is the journal so far: it lets
        ``/optimizer`` name the population of a
        generation asked in an earlier session. ``compression`` and the chunking of
        ``/joint_samples`` (``message_span_s``, ``pace_s``, ``max_chunk_s``: see the module's
        docstring; ``pace_s=0`` writes a chunk per ``message_span_s`` at any speed) are
        described in ``docs/recordings.md``; ``fsync=False`` skips the fsync at the end of
        each trial; ``wall_ns`` is the wall clock (ns since the epoch) and ``monotonic``
        the clock of ``pace_s`` (s), for tests.
        Errors writing the file are raised as :class:`StorageError` (the session stops
        safely); a file that cannot even be started is removed again."""
        self.message_span_s = float(message_span_s)
        self.pace_s = float(pace_s)
        self.max_chunk_s = max(float(max_chunk_s), self.message_span_s)
        self._fsync = fsync
        self._wall_ns = wall_ns
        self._monotonic = monotonic
        self._chunk_written = monotonic()  # when the last chunk of samples was written
        self._lock = threading.RLock()
        self._closed = False
        self.failure: StorageError | None = None
        self._steps = {s.id: s for s in plan.steps}
        self._population: dict[int, list[dict[str, Any]]] = {}
        for event in history:
            self._remember(event)
        self._attempt: _Attempt | None = None
        self._break_end_ns = 0
        self.started_ns = self._cursor = int(wall_ns())
        self.path = Path(path)
        with storage_errors(self.path):
            self.path = _free_path(self.path)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # lives as long as the recorder; every message is flushed to the OS (Writer.flush)
            self._fh = open(self.path, "xb", buffering=_BUFFER_BYTES)  # noqa: SIM115
        try:
            self._start(participant, study, day, config_yaml, plan, compression, config)
        except OSError as exc:
            error = self._failed(exc)
            self._closed = True
            with contextlib.suppress(OSError):
                self.path.unlink(missing_ok=True)  # no session in it yet
            raise error from exc

    def _start(self, participant: str, study: str, day: int, config_yaml: str,
               plan: DayPlan, compression: str, config: dict[str, Any] | None) -> None:
        """The file's header, the session's config and plan (the first messages)."""
        if self._fsync:
            fsync_dir(self.path.parent)  # the new file survives a power cut
        self._writer = BulkWriter(self._fh, chunk_size=64 * 1024 * 1024,
                                  compression=_COMPRESSION[compression])
        self._writer.start(library=f"hilo-protocol/{__version__}; {MCAP_LIBRARY}")
        self._channels = self._register()
        self._writer.add_metadata("hilo_protocol", {
            "participant": participant, "study": study, "day": str(day),
            "format_version": str(FORMAT_VERSION), "sample_encoding": "cdr",
            "version": __version__})
        self._write(Topic.CONFIG, self.started_ns, {
            "participant": participant, "study": study, "day": int(day),
            "started_ns": self.started_ns, "yaml": config_yaml,
            "config": _yaml_to_object(config_yaml) if config is None else config,
            "format_version": FORMAT_VERSION,
            "sample_encoding": "cdr"})
        self._write(Topic.PLAN, self.started_ns, _plan_message(plan))
        self._sync()

    def _register(self) -> dict[Topic, int]:
        channels: dict[Topic, int] = {}
        for topic in RECORDED_TOPICS:
            if topic == Topic.JOINT_SAMPLES:
                sid = self._writer.register_schema(joint_sample.SCHEMA_NAME, "ros2msg",
                                                   joint_sample.DEFINITION.encode())
                channels[topic] = self._writer.register_channel(str(topic), "cdr", sid)
                continue
            schema = schema_for(topic)
            sid = self._writer.register_schema(schema["title"], "jsonschema",
                                               schema_bytes(schema))
            channels[topic] = self._writer.register_channel(str(topic), "json", sid)
        return channels

    # -- observer API --------------------------------------------------------------------
    def on_event(self, event: dict[str, Any]) -> None:
        """Record a journaled event on ``/events`` and, as it applies, the other topics."""
        with self._lock, critical_section():
            if self._closed or self.failure is not None:
                return
            try:
                self._record_event(event)
            except OSError as exc:
                raise self._failed(exc) from exc

    def _record_event(self, event: dict[str, Any]) -> None:
        name = event.get("event")
        self._remember(event)
        if name in (EventName.trial_started, EventName.trial_completed, EventName.trial_aborted):
            self._end_attempt()
        elif name == EventName.break_completed:
            self._cursor = max(self._cursor, self._break_end_ns)
        t = self._now()
        if name == EventName.trial_started:
            self._attempt = _Attempt(str(event["step"]), int(event.get("attempt", 1)), t,
                                     end_ns=t, stiffness=_gains(event.get("stiffness")))
        elif name == EventName.break_started:
            self._break_end_ns = t + int(float(event.get("duration_s", 0.0)) * 1e9)
        self._write(Topic.EVENTS, t, event)
        self._derived(name, event, t)
        self._writer.flush()
        if name in (EventName.trial_completed, EventName.trial_aborted,
                    EventName.session_interrupted, EventName.session_ended,
                    EventName.day_completed):
            self._sync()

    def on_samples(self, step: Step, block: SampleBlock) -> None:
        """Buffer ``block`` and write every whole chunk (≤ ``message_span_s``) of it.

        Only a write is a critical section (signals deferred until it is whole): most
        blocks are only buffered, and a critical section costs ~10 µs a block."""
        if len(block) == 0:
            return
        with self._lock:
            if self._closed or self.failure is not None:
                return
            try:
                self._record_samples(step, block)
            except OSError as exc:
                raise self._failed(exc) from exc

    def _record_samples(self, step: Step, block: SampleBlock) -> None:
        a = self._attempt
        if a is None or a.step != step.id:  # samples without trial_started
            with critical_section():
                self._end_attempt()
            start = self._now()
            a = self._attempt = _Attempt(step.id, 0, start, end_ns=start)
        a.buffer.append(block)
        a.buffered += len(block)
        if not a.per_message:
            a.per_message = self._samples_in(a.buffer, self.message_span_s)
            a.per_chunk = self._samples_in(a.buffer, self.max_chunk_s)
            if not a.per_message:
                return  # one sample so far: its period is not known yet
        if a.buffered < a.per_message:
            return  # no whole chunk yet (per_chunk ≥ per_message)
        if a.buffered < a.per_chunk and self._monotonic() - self._chunk_written < self.pace_s:
            return  # faster than the device's pace, under max_chunk_s: keep buffering
        with critical_section():
            while a.buffered >= a.per_chunk:
                self._write_samples(a, a.per_chunk)
            if (a.buffered >= a.per_message
                    and self._monotonic() - self._chunk_written >= self.pace_s):
                while a.buffered >= a.per_message:  # at the device's pace: a second a chunk
                    self._write_samples(a, a.per_message)

    def close(self) -> None:
        """Write the buffered samples, the summary and the index; close the file.

        Idempotent; call it on every way out of a session (Ctrl-C included)."""
        with self._lock, critical_section():
            if self._closed:
                return
            self._closed = True
            if self.failure is not None:
                return  # _failed closed the file
            try:
                self._end_attempt()
                self._writer.finish()
                self._fh.flush()
                if self._fsync:
                    os.fsync(self._fh.fileno())
                self._fh.close()
            except OSError as exc:
                raise self._failed(exc) from exc

    def _failed(self, exc: OSError) -> StorageError:
        """Remember the failure and close the file (what is buffered may be lost)."""
        self.failure = StorageError.from_os_error(self.path, exc)
        with contextlib.suppress(OSError):
            self._fh.close()
        return self.failure

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return self._closed

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- samples -------------------------------------------------------------------------
    def _samples_in(self, blocks: list[SampleBlock], span_s: float) -> int:
        """How many samples ``span_s`` holds at the period of ``blocks`` (0: not known)."""
        times = np.concatenate([b.time_s for b in blocks])
        if times.size < 2:
            return 0
        period = float(times[-1] - times[0]) / (times.size - 1)
        if not period > 0:
            return int(times.size)
        return max(1, round(span_s / period))

    def _write_samples(self, a: _Attempt, count: int) -> None:
        """Write the first ``count`` buffered samples of ``a`` as one chunk, a message each."""
        joined = a.buffer[0] if len(a.buffer) == 1 else SampleBlock.concatenate(a.buffer)
        if len(joined) == count:
            block, a.buffer = joined, []
        else:  # views, no copies: a long block is cut into messages in linear time
            block, rest = _slice(joined, 0, count), _slice(joined, count, len(joined))
            a.buffer = [rest]
        a.buffered = sum(len(b) for b in a.buffer)
        times = block.time_s
        log_times = a.origin_ns + np.round(np.asarray(times) * 1e9).astype(np.int64)
        payloads = joint_sample.encode_block(block, a.step, a.attempt, a.stiffness)
        self._writer.add_messages(self._channels[Topic.JOINT_SAMPLES], log_times, payloads)
        period = float(times[-1] - times[0]) / (len(times) - 1) if len(times) > 1 else 0.0
        a.end_ns = max(a.end_ns, a.origin_ns + round((float(times[-1]) + period) * 1e9))
        self._cursor = max(self._cursor, a.end_ns)
        self._chunk_written = self._monotonic()
        crashpoint("recorder.after_samples")

    def _end_attempt(self) -> None:
        """Write what is buffered of the attempt being recorded, and forget it."""
        a = self._attempt
        if a is None:
            return
        # counted again: a stop may have landed between a block's append and its count
        # (buffering is not a critical section, only writes are)
        a.buffered = sum(len(b) for b in a.buffer)
        if a.buffered:
            self._write_samples(a, a.buffered)
        self._cursor = max(self._cursor, a.end_ns)
        self._attempt = None

    # -- events --------------------------------------------------------------------------
    def _remember(self, event: dict[str, Any]) -> None:
        if event.get("event") == EventName.generation_asked:
            self._population[int(event["generation"])] = list(event.get("candidates", []))

    def _derived(self, name: Any, event: dict[str, Any], t: int) -> None:
        """The ``/steps``, ``/costs`` and ``/optimizer`` messages an event implies."""
        status = {EventName.trial_started: "started", EventName.trial_completed: "completed",
                  EventName.trial_aborted: "aborted", EventName.break_started: "started",
                  EventName.break_completed: "completed",
                  EventName.break_interrupted: "interrupted"}
        if name in status:
            self._write(Topic.STEPS, t, self._step_message(event, status[name]))
        if name == EventName.trial_completed:
            self._write(Topic.COSTS, t, _cost_message(event))
        elif name == EventName.generation_told:
            generation = int(event["generation"])
            self._write(Topic.OPTIMIZER, t, {
                "seq": event.get("seq"), "generation": generation,
                "population": self._population.get(generation),
                "costs": event.get("costs"), "mean": event.get("mean"),
                "sigma": event.get("sigma"), "covariance": event.get("covariance"),
                "recommended": event.get("recommended"), "status": event.get("status")})

    def _step_message(self, event: dict[str, Any], status: str) -> dict[str, Any]:
        step_id = str(event.get("step"))
        step = self._steps.get(step_id)
        is_trial = str(event["event"]).startswith("trial")
        msg: dict[str, Any] = {
            "seq": event.get("seq"), "step": step_id, "kind": "trial" if is_trial else "break",
            "status": status, "day": event.get("day"),
            "phase": event.get("phase", None if step is None else str(step.phase)),
            "attempt": event.get("attempt") if is_trial else None,
            "duration_s": None if step is None else step.duration_s,
            "discard_s": None if step is None or not is_trial else step.discard_s,
            "stiffness": event.get("stiffness"), "damping": event.get("damping"),
            "n_samples": event.get("n_samples"), "cost": event.get("cost"),
            "reason": event.get("reason")}
        msg.update({k: event.get(k) for k in _IDENTITY})
        return msg

    # -- low level -----------------------------------------------------------------------
    def _now(self) -> int:
        """The session timeline's present: wall time, or protocol time if that is later."""
        self._cursor = max(self._cursor, int(self._wall_ns()))
        return self._cursor

    def _write(self, topic: Topic, log_time: int, message: dict[str, Any]) -> None:
        self._writer.add_message(self._channels[topic], log_time, _dumps(message), log_time)

    def _sync(self) -> None:
        self._writer.flush()
        if self._fsync:
            os.fsync(self._fh.fileno())


def _gains(value: Any) -> np.ndarray | None:
    """A 2×2 stiffness of an event, or None (then the samples record NaN)."""
    try:
        gains = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    return gains.reshape(2, 2) if gains.size == 4 else None


def _slice(block: SampleBlock, start: int, stop: int) -> SampleBlock:
    return SampleBlock(time_s=block.time_s[start:stop], angle=block.angle[start:stop],
                       reference=block.reference[start:stop],
                       tracking_error=block.tracking_error[start:stop],
                       torque=block.torque[start:stop], phase=block.phase[start:stop])


def _cost_message(event: dict[str, Any]) -> dict[str, Any]:
    keys = ("seq", "step", "day", "phase", "attempt", *_IDENTITY, "trained_stiffness",
            "stiffness", "damping", "cost", "n_samples", "discard_s")
    return {k: event.get(k) for k in keys}


def _plan_message(plan: DayPlan) -> dict[str, Any]:
    def step(s: Step) -> dict[str, Any]:
        return {"id": s.id, "kind": str(s.kind), "phase": str(s.phase),
                "duration_s": s.duration_s, "discard_s": s.discard_s,
                "condition": None if s.condition is None else str(s.condition),
                "bout": s.bout, "trial": s.trial, "generation": s.generation, "round": s.round}

    return {"day": plan.day, "duration_s": plan.duration_s,
            "steps": [step(s) for s in plan.steps],
            "validation_order": [[str(c) for c in r] for r in plan.validation_order]}


def _yaml_to_object(text: str) -> Any:
    """The YAML config as a JSON-able object (None if it cannot be converted)."""
    try:
        from omegaconf import OmegaConf

        obj = OmegaConf.to_container(OmegaConf.create(text), resolve=True)
        json.dumps(obj, allow_nan=False)
        return obj
    except Exception:  # the YAML text is recorded either way
        return None
