"""The topics of a recording and their schemas (documented in ``docs/recordings.md``).

Every topic but the joint samples is JSON (MCAP message encoding ``json``) described by
a JSON Schema (schema encoding ``jsonschema``), so Foxglove and any JSON library can
decode a recording without this package. The joint samples (``/joint_samples``, format
version 2) are one message per sample in ROS 2 CDR with a ``ros2msg`` schema
(:mod:`hilo_protocol.recording.joint_sample`).

Format version 1 (the release before) wrote the samples instead as ``/joints``, blocks
of about one second whose columns were base64 strings of float64 (``x-dtype: "<f8"``)
or JSON arrays of numbers; :func:`joints_schema` describes them, and the reader still
reads them.
"""

from __future__ import annotations

import json
from enum import StrEnum
from typing import Any

from hilo_protocol.core_types import JOINTS, LEGS

#: Version of the recording layout (the ``hilo_protocol`` metadata record names it).
FORMAT_VERSION = 2

#: Schema dialect declared by every schema.
DIALECT = "https://json-schema.org/draft/2020-12/schema"


class Topic(StrEnum):
    """The topics of a recording."""

    CONFIG = "/config"
    PLAN = "/plan"
    EVENTS = "/events"
    STEPS = "/steps"
    JOINTS = "/joints"  # format version 1 only: 1-s blocks of samples
    JOINT_SAMPLES = "/joint_samples"  # format version 2: a message per sample
    COSTS = "/costs"
    OPTIMIZER = "/optimizer"


#: The topics a recording of this version has.
RECORDED_TOPICS: tuple[Topic, ...] = tuple(t for t in Topic if t != Topic.JOINTS)


class SampleEncoding(StrEnum):
    """How the sample columns of ``/joints`` were written (format version 1)."""

    BASE64 = "base64"
    NUMBERS = "numbers"


#: Per-joint quantities of a sample, their unit and meaning.
QUANTITIES: dict[str, tuple[str, str]] = {
    "angle": ("rad", "actual joint angle"),
    "reference": ("rad", "q_ref, the point of the reference path closest to the actual pose"),
    "tracking_error": ("rad", "q_ref − q_act after the dead band (0 inside it)"),
    "torque": ("Nm", "assistance torque applied by the exoskeleton"),
}


def joint_columns(quantity: str) -> list[str]:
    """The four column names of ``quantity``, legs × joints in anatomical order."""
    return [f"{quantity}_{leg}_{joint}" for leg in LEGS for joint in JOINTS]


#: Every sample column of ``/joints`` (format 1) and of :meth:`TrialSamples.to_dict`.
SAMPLE_COLUMNS: tuple[str, ...] = (
    "time_s", "phase", *(c for q in QUANTITIES for c in joint_columns(q)))


def _column_description(name: str) -> str:
    if name == "time_s":
        return "seconds since the trial started (each sample's own timestamp)"
    if name == "phase":
        return "gait phase of the trained leg in [0, 1); NaN where unknown"
    quantity, leg, joint = name.rsplit("_", 2)
    unit, meaning = QUANTITIES[quantity]
    return f"{meaning}, {leg} {joint} [{unit}]"


def _column_schema(name: str, encoding: SampleEncoding) -> dict[str, Any]:
    text = _column_description(name)
    if encoding == SampleEncoding.BASE64:
        return {"type": "string", "contentEncoding": "base64",
                "contentMediaType": "application/octet-stream", "x-dtype": "<f8",
                "description": f"{text}; n little-endian float64 values, base64-encoded"}
    return {"type": "array", "items": {"type": ["number", "null"]},
            "description": f"{text}; null where the value is not finite"}


def _obj(title: str, description: str, properties: dict[str, Any],
         required: list[str] | None = None) -> dict[str, Any]:
    schema: dict[str, Any] = {"$schema": DIALECT, "title": title, "description": description,
                              "type": "object", "properties": properties}
    schema["required"] = list(properties) if required is None else required
    return schema


def _t(kind: str | list[str], description: str, **extra: Any) -> dict[str, Any]:
    return {"type": kind, "description": description, **extra}


_NUM = {"type": "number"}
_MATRIX = {"type": "array", "items": {"type": "array", "items": _NUM}}
_MATRIX_OR_NULL = {"type": ["array", "null"], "items": {"type": "array", "items": _NUM}}
_LEGS_JOINTS = "[leg][joint], legs (left, right) × joints (hip, knee)"
_COST = _obj("cost", "the terms of Eq. 1", {
    "total": _t("number", "effort + tracking + stiffness"),
    "effort": _t("number", "w1/J1 · mean(uᵀu) over the kept samples"),
    "tracking": _t("number", "w2/J2 · mean(ΔqᵀΔq) in degrees² over the kept samples"),
    "stiffness": _t("number", "w3/J3 · ΣK")})
_COST.pop("$schema")

_IDENTITY: dict[str, Any] = {
    "generation": _t(["integer", "null"], "optimiser generation (optimisation trials)"),
    "bout": _t(["integer", "null"], "bout of the day (optimisation trials)"),
    "candidate": _t(["integer", "null"], "index of the candidate in its generation"),
    "sampled": _t(["array", "null"], "candidate as sampled by the optimiser (hip, knee)",
                  items=_NUM),
    "condition": _t(["string", "null"], "validation/familiarisation/final condition"),
    "round": _t(["integer", "null"], "validation round"),
}


def joints_schema(encoding: SampleEncoding) -> dict[str, Any]:
    """The schema of ``/joints`` for ``encoding`` (format version 1)."""
    props: dict[str, Any] = {
        "step": _t("string", "id of the trial step, e.g. d1/bout2/trial3"),
        "attempt": _t("integer", "attempt of the step (1, then 2 after an abort, …)"),
        "block": _t("integer", "index of this message within the attempt (0, 1, …)"),
        "t0_ns": _t("integer", "the trial's start on the session timeline [ns since the "
                    "Unix epoch]; sample i is at t0_ns + time_s[i]·1e9"),
        "n": _t("integer", "number of samples in this message"),
        "encoding": _t("string", "how the columns are written", enum=[str(encoding)]),
    }
    props.update({c: _column_schema(c, encoding) for c in SAMPLE_COLUMNS})
    return _obj("hilo.JointSamples", "consecutive joint samples of one trial attempt "
                "(≈1 s), column by column; legs are the participant's left and right", props)


CONFIG_SCHEMA = _obj("hilo.SessionConfig", "the resolved configuration at session start", {
    "participant": _t("string", "participant id"),
    "study": _t("string", "study (protocol) name"),
    "day": _t("integer", "day of the study this session runs"),
    "started_ns": _t("integer", "wall time the recording opened [ns since the Unix epoch]"),
    "yaml": _t("string", "the resolved configuration, YAML text"),
    "config": _t(["object", "null"], "the same configuration as a JSON object"),
    "format_version": _t("integer", "version of this recording layout"),
    "sample_encoding": _t("string", "encoding of the joint samples: cdr (/joint_samples, "
                          "format 2); base64 or numbers (/joints columns, format 1)",
                          enum=["cdr", *SampleEncoding]),
})

_STEP = _obj("step", "one step of the plan", {
    "id": _t("string", "stable step id"),
    "kind": _t("string", "trial or break", enum=["trial", "break"]),
    "phase": _t("string", "familiarisation, optimisation, validation or final"),
    "duration_s": _t("number", "planned duration [s]"),
    "discard_s": _t("number", "seconds at the start of a trial the cost ignores"),
    "condition": _IDENTITY["condition"], "bout": _IDENTITY["bout"],
    "trial": _t(["integer", "null"], "1-based trial of its bout"),
    "generation": _IDENTITY["generation"], "round": _IDENTITY["round"],
})
_STEP.pop("$schema")

PLAN_SCHEMA = _obj("hilo.DayPlan", "the day's plan of steps at session start", {
    "day": _t("integer", "day of the study"),
    "duration_s": _t("number", "planned total duration [s]"),
    "steps": _t("array", "every step of the day, in order", items=_STEP),
    "validation_order": _t("array", "validation conditions of each round, in order",
                           items={"type": "array", "items": {"type": "string"}}),
})

EVENTS_SCHEMA = _obj("hilo.Event", "an engine event exactly as journaled (see "
                     "docs/recordings.md for the fields of each event)", {
    "seq": _t("integer", "journal sequence number"),
    "event": _t("string", "event name, e.g. trial_started"),
    "time": _t("string", "wall time the event was journaled, ISO 8601"),
    "step": _t("string", "step id, for step events"),
    "day": _t("integer", "day of the study"),
    "attempt": _t("integer", "attempt of a trial"),
    "reason": _t("string", "why a trial, break or session stopped"),
}, required=["seq", "event", "time"])
EVENTS_SCHEMA["additionalProperties"] = True

STEPS_SCHEMA = _obj("hilo.StepStatus", "a step started or ended", {
    "seq": _t("integer", "journal sequence number of the event"),
    "step": _t("string", "step id"),
    "kind": _t("string", "trial or break", enum=["trial", "break"]),
    "status": _t("string", "what happened",
                 enum=["started", "completed", "aborted", "interrupted"]),
    "day": _t(["integer", "null"], "day of the study"),
    "phase": _t(["string", "null"], "phase of the protocol"),
    "attempt": _t(["integer", "null"], "attempt of a trial (null for breaks)"),
    "duration_s": _t(["number", "null"], "planned duration [s]"),
    "discard_s": _t(["number", "null"], "seconds the cost ignores at the start"),
    "stiffness": {**_MATRIX_OR_NULL, "description": "started: commanded stiffness, completed: "
                  f"applied stiffness [Nm/rad], {_LEGS_JOINTS}"},
    "damping": {**_MATRIX_OR_NULL, "description": "applied damping [Nm·s/rad] "
                f"(completed trials), {_LEGS_JOINTS}"},
    "n_samples": _t(["integer", "null"], "samples the device returned (ended trials)"),
    "cost": {**_COST, "type": ["object", "null"], "description": "the terms of Eq. 1 "
             "(completed trials)"},
    "reason": _t(["string", "null"], "why it was aborted or interrupted"),
    **_IDENTITY,
})

COSTS_SCHEMA = _obj("hilo.TrialCost", "the cost of a completed trial", {
    "seq": _t("integer", "journal sequence number of trial_completed"),
    "step": _t("string", "step id"),
    "day": _t("integer", "day of the study"),
    "phase": _t("string", "phase of the protocol"),
    "attempt": _t("integer", "the attempt that completed"),
    **_IDENTITY,
    "trained_stiffness": _t("array", "applied stiffness of the trained leg (hip, knee) "
                            "[Nm/rad]", items=_NUM),
    "stiffness": {**_MATRIX, "description": f"applied stiffness [Nm/rad], {_LEGS_JOINTS}"},
    "damping": {**_MATRIX, "description": f"applied damping [Nm·s/rad], {_LEGS_JOINTS}"},
    "cost": _COST,
    "n_samples": _t("integer", "samples of the trial"),
    "discard_s": _t("number", "seconds at the start the cost ignores"),
})

_CANDIDATE = {"type": "object", "properties": {
    "index": _t("integer", "candidate index in the generation"),
    "sampled": _t("array", "as sampled (hip, knee) [Nm/rad]", items=_NUM),
    "applied": _t("array", "as applied after bounds (hip, knee) [Nm/rad]", items=_NUM)},
    "required": ["index", "sampled", "applied"]}

OPTIMIZER_SCHEMA = _obj("hilo.OptimizerState", "the optimiser after a generation was told", {
    "seq": _t("integer", "journal sequence number of generation_told"),
    "generation": _t("integer", "generation number (across days)"),
    "population": _t(["array", "null"], "the generation's candidates (null if asked before "
                     "any session this recording knows of)", items=_CANDIDATE),
    "costs": _t("array", "cost of each candidate, in candidate order", items=_NUM),
    "mean": _t("array", "distribution mean after the update (hip, knee) [Nm/rad]",
               items=_NUM),
    "sigma": _t("number", "step size σ after the update [Nm/rad]"),
    "covariance": {**_MATRIX, "description": "covariance matrix C after the update"},
    "recommended": _t(["array", "null"], "the stiffness the optimiser recommends after the "
                      "update (hip, knee) [Nm/rad]; the mean for CMA-ES", items=_NUM),
    "status": _t(["object", "null"], "optimiser-specific figures (docs/optimizers.md)"),
})


def schema_for(topic: Topic, encoding: SampleEncoding = SampleEncoding.BASE64
               ) -> dict[str, Any]:
    """The JSON schema of ``topic`` (``/joints``: of format version 1, for ``encoding``;
    ``/joint_samples`` has a ``ros2msg`` schema instead, see :mod:`.joint_sample`)."""
    if topic == Topic.JOINT_SAMPLES:
        raise ValueError(f"{topic} has a ros2msg schema, not a JSON schema")
    if topic == Topic.JOINTS:
        return joints_schema(encoding)
    return {Topic.CONFIG: CONFIG_SCHEMA, Topic.PLAN: PLAN_SCHEMA, Topic.EVENTS: EVENTS_SCHEMA,
            Topic.STEPS: STEPS_SCHEMA, Topic.COSTS: COSTS_SCHEMA,
            Topic.OPTIMIZER: OPTIMIZER_SCHEMA}[topic]


def schema_bytes(schema: dict[str, Any]) -> bytes:
    """The schema as stored in the MCAP schema record (UTF-8 JSON)."""
    return json.dumps(schema, ensure_ascii=False, indent=1).encode()
