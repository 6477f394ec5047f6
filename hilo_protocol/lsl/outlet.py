"""The session's LSL outlets: every journal event as a marker, the joint samples as a stream.

:class:`LslStreams` is a session observer (non-critical: a failure is journaled as
``observer_failed`` and the outlets are detached, the study goes on). It owns up to two
outlets, both named after the study and the participant so a recorder can tell sessions
apart:

- **markers** (type ``Markers``, one string channel, irregular rate): each journal event
  as compact JSON — the journal line without its checksum, so ``seq`` joins a marker to
  its line — stamped on LSL's clock with the moment the journal read the event's
  ``time`` (:attr:`Journal.last_clock`), pushed once the event is durable;
- **samples** (``lsl.samples=true``; type ``Exoskeleton``, float32 at the device rate):
  :data:`CHANNELS`, described in the stream's XML header. A trial's sample at trial time
  ``t`` is stamped ``anchor + t``, ``anchor`` being when its first block arrived minus
  that block's last sample time.

:meth:`LslStreams.clock_mapping` is the ``lsl_clock_mapped`` event's fields: LSL's clock
and the wall clock read together, so markers and samples map onto the journal's times.
See docs/lsl.md.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hilo_protocol.config.schema import AppConfig
from hilo_protocol.core_types import JOINTS, LEGS, SampleBlock
from hilo_protocol.day_plan import Step
from hilo_protocol.recording.schemas import QUANTITIES
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import Event, Journal

log = logging.getLogger(__name__)

#: The LSL type of each stream.
MARKERS_TYPE = "Markers"
SAMPLES_TYPE = "Exoskeleton"
#: XDF channel types of the per-joint quantities.
_CHANNEL_TYPES = {"angle": "Angle", "reference": "Angle", "tracking_error": "Angle",
                  "torque": "Torque"}


@dataclass(frozen=True)
class Channel:
    """One channel of the samples stream, as its XML description names it."""

    label: str
    unit: str
    type: str
    meaning: str


def _channels() -> tuple[Channel, ...]:
    channels = [Channel("time_s", "s", "Time", "seconds since the trial started"),
                Channel("phase", "cycle", "GaitPhase",
                        "gait phase of the trained leg in [0, 1); NaN where unknown")]
    for quantity, (unit, meaning) in QUANTITIES.items():
        channels += [Channel(f"{quantity}_{leg}_{joint}", unit, _CHANNEL_TYPES[quantity],
                             f"{meaning} ({leg} {joint})")
                     for leg in LEGS for joint in JOINTS]
    return tuple(channels)


#: The samples stream's channels, in order: 2 + 4 quantities × 2 legs × 2 joints = 18.
CHANNELS: tuple[Channel, ...] = _channels()


def stream_names(study: str, participant: str, kind: str) -> tuple[str, str]:
    """(name, source_id) of the ``kind`` stream (``markers`` or ``samples``)."""
    return (f"hilo {study} {participant} {kind}",
            f"hilo-protocol/{study}/{participant}/{kind}")


def marker_text(event: Event) -> str:
    """The marker of a journal event: its compact JSON (name, seq, time and fields)."""
    body = {k: v for k, v in event.items() if k != "crc"}
    return json.dumps(body, separators=(",", ":"), allow_nan=False)


def sample_matrix(block: SampleBlock) -> np.ndarray:
    """``block`` as an (N, len(CHANNELS)) float32 array, columns in :data:`CHANNELS` order."""
    n = len(block)
    per_joint = [np.asarray(getattr(block, q), dtype=np.float64).reshape(n, 4)
                 for q in QUANTITIES]
    return np.column_stack([block.time_s, block.phase, *per_joint]).astype(np.float32)


#: Where liblsl looks for its configuration, after ``$LSLAPICFG`` (docs/lsl.md).
CONFIG_FILES = ("lsl_api.cfg", "~/lsl_api/lsl_api.cfg", "/etc/lsl_api/lsl_api.cfg")
#: liblsl's configuration when the lab has none: its defaults, logging warnings and errors
#: only (its INFO lines would land in the operator's console).
QUIET_DEFAULT_CONFIG = "[log]\nlevel = -1\n"


def lab_config_file() -> Path | None:
    """The lsl_api.cfg liblsl will read, if there is one."""
    named = os.environ.get("LSLAPICFG")
    candidates = [named] if named else []
    for path in (Path(p).expanduser() for p in [*candidates, *CONFIG_FILES]):
        if path.is_file():
            return path
    return None


def read_together(lsl_clock: Callable[[], float], other: Callable[[], float],
                  tries: int = 5) -> tuple[float, float, float]:
    """(LSL time, ``other()``, uncertainty): ``other`` read between two LSL readings, whose
    midpoint is the LSL time and half their distance the uncertainty; the tightest of
    ``tries`` (a busy machine may pause the process between two readings)."""
    best: tuple[float, float, float] | None = None
    for _ in range(tries):
        before = lsl_clock()
        value = other()
        after = lsl_clock()
        if best is None or (after - before) / 2 < best[2]:
            best = ((before + after) / 2, value, (after - before) / 2)
    assert best is not None
    return best


class LslStreams:
    """The session's LSL outlets, an observer of its events and samples."""

    observer_name = "LSL outlet"

    def __init__(self, app: AppConfig) -> None:
        import pylsl  # the 'lsl' extra, checked by the CLI before the session

        self._lsl = pylsl
        if lab_config_file() is None:  # before liblsl's first call reads its configuration
            pylsl.set_config_content(QUIET_DEFAULT_CONFIG)
        study, participant = app.protocol.name, app.participant.id
        self._described = {"study": study, "participant": participant, "day": str(app.day),
                           "device": app.device.name, "host": socket.gethostname()}
        self.markers = self._outlet(study, participant, "markers", MARKERS_TYPE, 1,
                                    pylsl.IRREGULAR_RATE, pylsl.cf_string)
        self.samples = None
        if app.lsl.samples:
            self.samples = self._outlet(study, participant, "samples", SAMPLES_TYPE,
                                        len(CHANNELS), app.device.rate_hz, pylsl.cf_float32)
        self._anchors: dict[str, float] = {}  # step id → LSL time of the trial's time 0
        self._journal: Journal | None = None
        lsl_time, mono, _ = read_together(pylsl.local_clock, time.monotonic)
        #: LSL time − time.monotonic() (the same clock on Linux: ≈ 0)
        self._monotonic_to_lsl = lsl_time - mono

    def follow(self, journal: Journal) -> None:
        """Stamp each marker with the moment ``journal`` read its event's time."""
        self._journal = journal

    def event_stamp(self, event: Event) -> float:
        """The LSL time of ``event``: when the journal read its time, if it says, else now."""
        now = self._lsl.local_clock()
        last = self._journal.last_clock if self._journal is not None else None
        if last is None or last[0] != event.get("seq"):
            return now
        return min(now, last[1] + self._monotonic_to_lsl)

    def _outlet(self, study: str, participant: str, kind: str, kind_type: str, count: int,
                rate: float, fmt: int) -> Any:
        name, source_id = stream_names(study, participant, kind)
        info = self._lsl.StreamInfo(name, kind_type, count, rate, fmt, source_id)
        desc = info.desc()
        desc.append_child_value("manufacturer", "hilo-protocol")
        hilo = desc.append_child("hilo")
        for key, value in self._described.items():
            hilo.append_child_value(key, value)
        if kind == "markers":
            hilo.append_child_value("format", "JSON of one journal event (docs/lsl.md)")
        else:
            channels = desc.append_child("channels")
            for ch in CHANNELS:
                node = channels.append_child("channel")
                for key in ("label", "unit", "type", "meaning"):
                    node.append_child_value(key, getattr(ch, key))
        # kept for a slow recorder: 10 min of samples, or 60 000 markers (100 per "second")
        return self._lsl.StreamOutlet(info, max_buffered=600)

    @property
    def outlets(self) -> list[Any]:
        """The open outlets (markers first)."""
        return [o for o in (self.markers, self.samples) if o is not None]

    def wait_for_recorders(self, timeout_s: float) -> list[str]:
        """Wait up to ``timeout_s`` in all for a consumer on each outlet; the names of the
        streams that still have none."""
        deadline = time.monotonic() + timeout_s
        for outlet in self.outlets:
            # in short waits: Ctrl-C (a Python signal handler) runs between two of them
            while not outlet.have_consumers() and time.monotonic() < deadline:
                outlet.wait_for_consumers(min(0.1, max(0.0, deadline - time.monotonic())))
        return [o.get_info().name() for o in self.outlets if not o.have_consumers()]

    def clock_mapping(self) -> dict[str, Any]:
        """The fields of ``lsl_clock_mapped``: LSL's clock beside the wall clock, read
        together (``uncertainty_s`` is half the time between the two LSL readings), and
        the streams."""
        lsl_time, wall, uncertainty = read_together(self._lsl.local_clock, time.time)
        streams = [{"name": info.name(), "type": info.type(), "source_id": info.source_id(),
                    "channels": info.channel_count(), "rate_hz": info.nominal_srate()}
                   for info in (o.get_info() for o in self.outlets)]
        return {"lsl_clock": lsl_time, "wall_time": wall,
                "uncertainty_s": uncertainty, "streams": streams,
                "liblsl": self._lsl.library_version()}

    def on_event(self, event: Event) -> None:
        """Push the event as a marker, stamped with its own moment (:meth:`event_stamp`)."""
        stamp = self.event_stamp(event)
        if event.get("event") == EventName.trial_started:
            self._anchors.pop(str(event.get("step")), None)  # a new attempt: a new anchor
        self.markers.push_sample([marker_text(event)], stamp)

    def on_samples(self, step: Step, block: SampleBlock) -> None:
        """Push a block of samples, each stamped with its trial time after the anchor."""
        if self.samples is None or len(block) == 0:
            return
        now = self._lsl.local_clock()
        anchor = self._anchors.setdefault(step.id, now - float(block.time_s[-1]))
        stamps = anchor + np.asarray(block.time_s, dtype=np.float64)
        self.samples.push_chunk(sample_matrix(block), stamps.tolist())

    def close(self, linger_s: float = 1.0) -> None:
        """Let connected recorders take what is queued (up to ``linger_s``), then close."""
        if any(o.have_consumers() for o in self.outlets):
            time.sleep(linger_s)  # liblsl has no flush; its sender threads empty the queue
        self.markers = self.samples = None  # type: ignore[assignment]
