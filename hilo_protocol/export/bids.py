"""A BIDS dataset of motion data (BIDS-motion) from a study's recordings.

A participant is a subject (``sub-S1``), a study day a session (``ses-day1``), a
session's recording a run (``run-1`` for ``d1-session01.mcap``, ``run-2`` for the
session that resumed the day); the task is the study (``task-quick``) and the tracking
system the device (``tracksys-sim``). A run's ``_motion.tsv`` holds every sample the
recording holds, trial after trial (no header, as BIDS-motion wants, channels in
``_channels.tsv`` order); its ``_events.tsv`` has a row per trial attempt, break and
pause, from the journal, its onset on the recording's timeline. See docs/export.md.
"""

from __future__ import annotations

import datetime as dt
import re
from pathlib import Path
from typing import Any

import numpy as np

from hilo_protocol import __version__
from hilo_protocol.core_types import JOINTS, LEGS
from hilo_protocol.errors import UserError
from hilo_protocol.export.source import Participant, Run, Study
from hilo_protocol.export.tables import number_lines, write_json, write_rows
from hilo_protocol.export.trials import Report, trained_leg
from hilo_protocol.recording.reader import TrialSamples
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import Event

BIDS_VERSION = "1.10.0"
MISSING = "n/a"

#: Per-joint channels: quantity → (BIDS type, unit, description).
JOINT_CHANNELS: dict[str, tuple[str, str, str]] = {
    "angle": ("JNTANG", "rad", "actual joint angle, flexion positive"),
    "reference": ("MISC", "rad", "q_ref, the point of the reference path closest to the "
                                 "actual pose"),
    "tracking_error": ("MISC", "rad", "q_ref − q_act after the dead band (0 inside it)"),
    "torque": ("MISC", "N.m", "assistance torque applied by the exoskeleton, flexion "
                              "positive"),
}

#: The columns of ``_events.tsv`` after ``onset`` and ``duration`` and their meaning.
EVENT_COLUMNS: dict[str, str] = {
    "trial_type": "familiarisation, optimisation, validation or final (a trial attempt); "
                  "break; pause",
    "step": "the protocol step, e.g. d1/bout2/trial3",
    "attempt": "the trial's attempt (1, then 2 after an abort, ...)",
    "status": "completed, aborted, or incomplete (the recording stops mid-trial)",
    "condition": "no_assistance, baseline, best or last_mean (trials outside optimisation)",
    "generation": "the optimiser's generation (optimisation trials)",
    "candidate": "0-based candidate of the generation (optimisation trials)",
    "round": "validation round",
    "k_hip": "hip stiffness of the trained leg (applied if completed, else commanded)",
    "k_knee": "knee stiffness of the trained leg (applied if completed, else commanded)",
    "cost": "the trial's cost (Eq. 1 of the paper), completed trials",
    "n_samples": "samples of the attempt in this run's _motion.tsv",
    "reason": "why the trial was aborted or the break interrupted",
    "journal_seq": "seq of the event in journal.jsonl that starts the row",
    "journal_time": "the journal's wall-clock time of that event",
}

#: BIDS-motion's channel types (each sidecar gives the count of every one).
CHANNEL_TYPES = ("ACCEL", "ANGACCEL", "GYRO", "JNTANG", "LATENCY", "MAGN", "MISC", "ORNT",
                 "POS", "VEL")

_UNITS = {"k_hip": "N.m/rad", "k_knee": "N.m/rad"}


def label(text: str) -> str:
    """A BIDS label: the letters and digits of ``text``."""
    out = re.sub(r"[^A-Za-z0-9]", "", text)
    if not out:
        raise UserError(f"{text!r} has no letter or digit for a BIDS label")
    return out


def channels(rate_hz: float) -> list[list[Any]]:
    """The rows of ``_channels.tsv``: name, component, type, tracked_point, units,
    sampling_frequency, description."""
    rows: list[list[Any]] = [
        ["latency", MISSING, "LATENCY", MISSING, "s", rate_hz,
         "time of the sample since the run's first sample, on the recording's timeline"],
        ["trial_time", MISSING, "MISC", MISSING, "s", rate_hz,
         "time of the sample since its trial started"],
        ["gait_phase", MISSING, "MISC", MISSING, MISSING, rate_hz,
         "gait phase of the trained leg in [0, 1); n/a where unknown"],
    ]
    for quantity, (kind, unit, meaning) in JOINT_CHANNELS.items():
        for leg in LEGS:
            for joint in JOINTS:
                rows.append([f"{quantity}_{leg}_{joint}", MISSING, kind, f"{leg}_{joint}", unit,
                             rate_hz, f"{meaning}, {leg} {joint}"])
    return rows


def sample_columns(trial: TrialSamples, origin_ns: int) -> list[np.ndarray]:
    """A trial's columns of ``_motion.tsv``, in :func:`channels` order."""
    n = len(trial)
    latency = (trial.log_time_ns - origin_ns) / 1e9
    columns = [latency, trial.time_s, trial.phase]
    for quantity in JOINT_CHANNELS:
        columns.extend(getattr(trial, quantity).reshape(n, 4).T)
    return columns


def export_bids(study: Study, out: Path) -> Report:
    """The dataset of ``study`` in ``out`` (an empty folder)."""
    report = Report()
    task = label(study.name)
    _dataset_files(study, out, task)
    report.files += 6
    subjects = [label(p.id) for p in study.participants]
    if len(set(subjects)) != len(subjects):
        raise UserError(f"participant ids {', '.join(p.id for p in study.participants)} "
                        "give the same BIDS label (their letters and digits) twice; export "
                        "them apart with --participants")
    for participant, sub in zip(study.participants, subjects, strict=True):
        report.notes.extend(participant.notes)
        _participant(participant, sub, task, out, report)
    return report


def _dataset_files(study: Study, out: Path, task: str) -> None:
    write_json(out / "dataset_description.json", {
        "Name": f"{study.name}: human-in-the-loop optimisation of exoskeleton assistance",
        "BIDSVersion": BIDS_VERSION,
        "DatasetType": "raw",
        "GeneratedBy": [{"Name": "hilo-protocol", "Version": __version__,
                         "Description": "hilo-export bids, from the study's journals and "
                                        "MCAP recordings"}],
    })
    first = study.participants[0].config
    rows = [[f"sub-{label(p.id)}", *(_participant_field(p, k) for k in _PARTICIPANT_FIELDS)]
            for p in study.participants]
    write_rows(out / "participants.tsv", ["participant_id", *_PARTICIPANT_FIELDS], rows,
               "\t", MISSING)
    write_json(out / "participants.json", {
        "trained_leg": {"Description": "the leg whose stiffness the study optimised",
                        "Levels": {"left": "left leg", "right": "right leg"}},
        "age": {"Description": "age", "Units": "year"},
        "sex": {"Description": "sex, as the participant's config gives it"},
        "height": {"Description": "body height", "Units": "m"},
        "mass": {"Description": "body mass", "Units": "kg"},
        "hilo_id": {"Description": "participant.id in hilo-protocol's data folder"},
    })
    write_json(out / f"task-{task}_events.json", {
        "onset": {"Description": "start, since the run's first sample", "Units": "s"},
        "duration": {"Description": "length of the trial, break or pause", "Units": "s"},
        **{k: {"Description": v, **({"Units": _UNITS[k]} if k in _UNITS else {})}
           for k, v in EVENT_COLUMNS.items()},
    })
    write_json(out / f"task-{task}_motion.json", {
        "TaskName": study.name,
        "TaskDescription": "walking in a lower-limb exoskeleton whose hip and knee "
                           "stiffness a human-in-the-loop optimiser tunes, trial by trial",
        "Instructions": "walk",
        "TrackingSystemName": str(first.get("device", {}).get("name", "exoskeleton")),
        "Manufacturer": "n/a",
        "ManufacturersModelName": str(first.get("device", {}).get("driver", "n/a")),
    })
    (out / "README.md").write_text(_readme(study), encoding="utf-8")


_PARTICIPANT_FIELDS = ("trained_leg", "age", "sex", "height", "mass", "hilo_id")


def _participant_field(p: Participant, key: str) -> Any:
    c = p.config.get("participant", {})
    return {"trained_leg": c.get("trained_leg"), "age": c.get("age"), "sex": c.get("sex"),
            "height": c.get("height_m"), "mass": c.get("mass_kg"), "hilo_id": p.id}[key]


def _readme(study: Study) -> str:
    names = ", ".join(p.id for p in study.participants)
    return (f"# {study.name}\n\nExported by `hilo-export bids` (hilo-protocol {__version__}) "
            f"from {study.root.name}/ ({names}).\n\nEach `ses-dayN` is a study day and each "
            "run a session's recording (a day resumed after an interruption has several). "
            "`_motion.tsv` holds the samples of every trial of the run in order; the "
            "`latency` channel places each on the run's timeline and `_events.tsv` says "
            "which trial it belongs to. See hilo-protocol's docs/export.md.\n")


def _participant(participant: Participant, sub: str, task: str, out: Path,
                 report: Report) -> None:
    by_day: dict[int, list[Run]] = {}
    for run in participant.runs:
        by_day.setdefault(run.day, []).append(run)
    for day, runs in sorted(by_day.items()):
        ses = f"ses-day{day}"
        folder = out / f"sub-{sub}" / ses / "motion"
        scans: list[list[Any]] = []
        for number, run in enumerate(runs, start=1):
            stem = f"sub-{sub}_{ses}_task-{task}"
            tracksys = label(str(run.config.get("device", {}).get("name", "exo")))
            motion = f"{stem}_tracksys-{tracksys}_run-{number}"
            if not run.attempts:
                report.notes.append(f"{participant.id} recordings/{run.path.name}: no trial "
                                    "recorded, no run written")
                continue
            folder.mkdir(parents=True, exist_ok=True)
            _run(participant, run, folder, motion, f"{stem}_run-{number}", report)
            scans.append([f"motion/{motion}_motion.tsv", _acq_time(run.started_ns),
                          f"recordings/{run.path.name}"])
        if scans:
            write_rows(out / f"sub-{sub}" / ses / f"sub-{sub}_{ses}_scans.tsv",
                       ["filename", "acq_time", "hilo_recording"], scans, "\t", MISSING)
            write_json(out / f"sub-{sub}" / ses / f"sub-{sub}_{ses}_scans.json", {
                "hilo_recording": {"Description": "the MCAP recording of the session, in "
                                                  "the participant's data folder"}})
            report.files += 2


def _acq_time(ns: int) -> str:
    when = dt.datetime.fromtimestamp(ns / 1e9, tz=dt.UTC)
    return when.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _run(participant: Participant, run: Run, folder: Path, motion: str, events: str,
         report: Report) -> None:
    origin: int | None = None
    last_ns = 0
    extents: dict[tuple[str, int], tuple[int, int, int]] = {}  # → start, end ns, samples
    spans = [0.0, 0]  # seconds between consecutive samples of a trial, and their number
    with open(folder / f"{motion}_motion.tsv", "w", encoding="utf-8") as fh:
        for attempt in run.attempts:
            trial = attempt.load()
            if missing := attempt.missing(run.rate_hz):
                report.notes.append(f"{participant.id} {missing}")
            if origin is None:
                origin = int(trial.log_time_ns[0]) if len(trial) else attempt.start_ns
            fh.writelines(x + "\n" for x in number_lines(sample_columns(trial, origin), "\t",
                                                         MISSING))
            end = attempt.start_ns
            if len(trial):
                last_ns = int(trial.log_time_ns[-1])
                end = int(last_ns + 1e9 / run.rate_hz)
            extents[(attempt.step, attempt.attempt)] = (attempt.start_ns, end, len(trial))
            if len(trial) > 1:
                spans[0] += float(trial.time_s[-1] - trial.time_s[0])
                spans[1] += len(trial) - 1
            report.trials += 1
            report.samples += len(trial)
            attempt.release()
    assert origin is not None
    rows = channels(run.rate_hz)
    write_rows(folder / f"{motion}_channels.tsv",
               ["name", "component", "type", "tracked_point", "units", "sampling_frequency",
                "description"], rows, "\t", MISSING)
    kinds = [r[2] for r in rows]
    write_json(folder / f"{motion}_motion.json", {
        "SamplingFrequency": run.rate_hz,
        "SamplingFrequencyEffective": round(spans[1] / spans[0], 6) if spans[0] else
        run.rate_hz,
        "RecordingDuration": (last_ns - origin) / 1e9 + 1.0 / run.rate_hz,
        "SoftwareVersions": f"hilo-protocol {_recorded_version(run)}",
        "MotionChannelCount": len(rows),
        "TrackedPointsCount": len(LEGS) * len(JOINTS),
        **{f"{k}ChannelCount": kinds.count(k) for k in CHANNEL_TYPES},
        "MissingValues": MISSING,
        "SubjectArtefactDescription": "the samples of the trials only: the breaks between "
                                      "trials are not recorded (see the latency channel)",
    })
    event_rows = events_rows(participant.journal, run, origin, extents)
    write_rows(folder / f"{events}_events.tsv", ["onset", "duration", *EVENT_COLUMNS],
               event_rows, "\t", MISSING)
    report.files += 4


def _recorded_version(run: Run) -> str:
    """The version of hilo-protocol that ran the session (its ``session_started``)."""
    for m in run.events:
        if m.data.get("event") == EventName.session_started and m.data.get("version"):
            return str(m.data["version"])
    return "n/a"


def events_rows(journal: list[Event], run: Run, origin_ns: int,
                extents: dict[tuple[str, int], tuple[int, int, int]]) -> list[list[Any]]:
    """A row per trial attempt, break and pause of the run: the journal's events, each at
    the log time the recording gave it."""
    at = run.event_times()
    ends: dict[tuple[str, str, int], Event] = {}
    for e in journal:
        if e["event"] in (EventName.trial_completed, EventName.trial_aborted):
            ends[("trial", e["step"], int(e.get("attempt", 1)))] = e
        elif e["event"] in (EventName.break_completed, EventName.break_interrupted):
            ends[("break", e["step"], 0)] = e
    trained = trained_leg(run.config)
    rows: list[list[Any]] = []
    pause: Event | None = None
    for e in journal:
        seq = int(e["seq"])
        if seq not in at:
            continue
        onset = (at[seq] - origin_ns) / 1e9
        if e["event"] == EventName.trial_started:
            key = (e["step"], int(e.get("attempt", 1)))
            _, end, n = extents.get(key, (at[seq], at[seq], 0))
            done = ends.get(("trial", *key))
            end = at.get(int(done["seq"]), end) if done else end
            status = done["event"].removeprefix("trial_") if done else "incomplete"
            k = (done or {}).get("stiffness") or e.get("stiffness")
            k_trained = k[trained] if k else [None, None]
            rows.append([onset, (end - at[seq]) / 1e9, e.get("phase"), e["step"], key[1],
                         status, e.get("condition"), e.get("generation"), e.get("candidate"),
                         e.get("round"), *k_trained, ((done or {}).get("cost") or {}).get(
                             "total"), n, (done or {}).get("reason"), seq, e.get("time")])
        elif e["event"] == EventName.break_started:
            done = ends.get(("break", e["step"], 0))
            end_ns = at.get(int(done["seq"])) if done else None
            duration = (end_ns - at[seq]) / 1e9 if end_ns else float(e.get("duration_s") or 0)
            rows.append([onset, duration, "break", e["step"], None,
                         done["event"].removeprefix("break_") if done else "incomplete",
                         None, None, None, None, None, None, None, None,
                         (done or {}).get("reason"), seq, e.get("time")])
        elif e["event"] == EventName.session_paused:
            pause = e
        elif e["event"] == EventName.session_resumed and pause is not None:
            start_ns = at[int(pause["seq"])]
            rows.append([(start_ns - origin_ns) / 1e9, (at[seq] - start_ns) / 1e9, "pause",
                         pause.get("step"), None, "completed", None, None, None, None, None,
                         None, None, None, None, int(pause["seq"]), pause.get("time")])
            pause = None
    rows.sort(key=lambda r: (r[0], r[-2]))
    return rows
