"""Recording sessions to MCAP (see ``docs/recordings.md``) and reading them back.

One file per session, ``recordings/d{day}-session{NN}.mcap`` in the participant's folder:
a message per joint sample on ``/joint_samples`` (ROS 2 CDR, :mod:`.joint_sample`), which
Foxglove plots, and JSON messages with JSON schemas on the other topics of :class:`Topic`.
Recordings of format 1 (``/joints`` blocks) are read too, and :mod:`.convert` rewrites
them in the current format.
"""

from typing import TYPE_CHECKING

from hilo_protocol.lazy import lazy_exports

if TYPE_CHECKING:
    from hilo_protocol.recording.reader import (
        RecordedMessage,
        Recording,
        RecordingNotFound,
        TrialSamples,
        decode,
        iter_costs,
        iter_events,
        iter_optimizer_states,
        iter_topic,
        list_recordings,
        load_trial,
    )
    from hilo_protocol.recording.schemas import SAMPLE_COLUMNS, SampleEncoding, Topic
    from hilo_protocol.recording.writer import Recorder, recording_path

# imported on first use: a session that records needs no reader, a reader no writer
__getattr__ = lazy_exports(__name__, {
    **dict.fromkeys(("RecordedMessage", "Recording", "RecordingNotFound", "TrialSamples",
                     "decode", "iter_costs", "iter_events", "iter_optimizer_states",
                     "iter_topic", "list_recordings", "load_trial"), "reader"),
    **dict.fromkeys(("SAMPLE_COLUMNS", "SampleEncoding", "Topic"), "schemas"),
    **dict.fromkeys(("Recorder", "recording_path"), "writer"),
})

__all__ = [
    "SAMPLE_COLUMNS",
    "RecordedMessage",
    "Recorder",
    "Recording",
    "RecordingNotFound",
    "SampleEncoding",
    "Topic",
    "TrialSamples",
    "decode",
    "iter_costs",
    "iter_events",
    "iter_optimizer_states",
    "iter_topic",
    "list_recordings",
    "load_trial",
    "recording_path",
]
