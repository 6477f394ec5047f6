"""The ``/joint_samples`` message: one joint sample of the device, as Foxglove plots it.

A message per sample, encoded as ROS 2 CDR (message encoding ``cdr``) and described by a
ROS 2 message definition (schema encoding ``ros2msg``, schema name
:data:`SCHEMA_NAME`). Foxglove and every MCAP library with ROS 2 support
(``mcap-ros2-support`` in Python, ``@foxglove/rosmsg2-serialization`` in TypeScript)
decode it without this package; its fields are plain numbers, so Foxglove's Plot panel
plots ``/joint_samples.angle_left_hip`` against the message's log time (the sample's
device time) or against another field (the cyclogram).

CDR was chosen by measurement (``docs/recordings.md``, "Speed"): all the sample fields
are float64, so a message has one size within a trial and a whole block of samples is
encoded by numpy at once, bit-exact. Field order puts the float64 fields first, right
after the 4-byte encapsulation header, so no field needs padding.
"""

from __future__ import annotations

import functools
import struct
from typing import Any

import numpy as np

from hilo_protocol.core_types import JOINTS, LEGS, SampleBlock
from hilo_protocol.recording.schemas import QUANTITIES

#: The schema's name (a ROS 2 style ``package/msg/Type``).
SCHEMA_NAME = "hilo/msg/JointSample"

#: CDR encapsulation header: little-endian plain CDR, no options.
ENCAPSULATION = bytes([0, 1, 0, 0])

#: Per-joint quantities of a sample: unit and meaning (those of format 1, plus stiffness).
JOINT_QUANTITIES: dict[str, tuple[str, str]] = {
    **QUANTITIES,
    "stiffness": ("Nm/rad", "stiffness commanded for the trial (trial_started); the device "
                  "clamps it to its limits, the applied values are in /costs"),
}


def _per_joint(quantity: str) -> list[str]:
    return [f"{quantity}_{leg}_{joint}" for leg in LEGS for joint in JOINTS]


#: The float64 fields of a message, in order.
FLOAT_FIELDS: tuple[str, ...] = (
    "time_s", "phase", *(f for q in JOINT_QUANTITIES for f in _per_joint(q)))


def _definition() -> str:
    lines = ["# One joint sample of a trial attempt at the device rate. The message's log",
             "# time is the sample's time: the trial's start plus time_s. Per-joint fields",
             "# are {quantity}_{leg}_{joint}, legs left/right, joints hip/knee.",
             "float64 time_s  # seconds since the trial started",
             "float64 phase  # gait phase of the trained leg in [0, 1); NaN where unknown"]
    for quantity, (unit, meaning) in JOINT_QUANTITIES.items():
        text = meaning.replace("−", "-")  # the definition stays ASCII
        lines += [f"float64 {f}  # {text} [{unit}]" for f in _per_joint(quantity)]
    lines += ["uint32 attempt  # attempt of the step (1, then 2 after an abort, ...)",
              "string step  # id of the trial step, e.g. d1/bout2/trial3"]
    return "\n".join(lines) + "\n"


#: The ROS 2 message definition stored as the schema (UTF-8 text).
DEFINITION = _definition()


@functools.lru_cache(maxsize=256)
def message_dtype(step: str) -> np.dtype:
    """The packed layout of one message of ``step`` (its size depends on the id's length)."""
    length = len(step.encode()) + 1  # CDR strings count their NUL terminator
    return np.dtype([("encapsulation", "u1", 4), ("values", "<f8", len(FLOAT_FIELDS)),
                     ("attempt", "<u4"), ("step_length", "<u4"), ("step", f"S{length}")])


def encode_block(block: SampleBlock, step: str, attempt: int,
                 stiffness: np.ndarray | None) -> np.ndarray:
    """The messages of ``block``'s samples: an (N, size) uint8 array, a row per sample."""
    n = len(block)
    dtype = message_dtype(step)
    out = np.empty(n, dtype=dtype)
    out["encapsulation"] = np.frombuffer(ENCAPSULATION, dtype="u1")
    values = out["values"]
    values[:, 0] = block.time_s
    values[:, 1] = block.phase
    for q, quantity in enumerate(("angle", "reference", "tracking_error", "torque")):
        values[:, 2 + 4 * q: 6 + 4 * q] = np.asarray(getattr(block, quantity)).reshape(n, 4)
    values[:, 18:22] = np.nan if stiffness is None else np.asarray(
        stiffness, dtype=float).reshape(4)
    out["attempt"] = attempt
    out["step_length"] = dtype["step"].itemsize
    out["step"] = step.encode()
    return out.view("u1").reshape(n, dtype.itemsize)


def decode_messages(data: list[bytes]) -> dict[str, Any]:
    """The columns of consecutive messages of one step: each float field an (N,) float64
    array, ``attempt`` an (N,) int array, ``step`` the step id (of the first message)."""
    if not data:
        return {**{f: np.zeros(0) for f in FLOAT_FIELDS},
                "attempt": np.zeros(0, dtype=np.int64), "step": None}
    first = decode_message(data[0])
    records = np.frombuffer(b"".join(data), dtype=message_dtype(first["step"]))
    columns: dict[str, Any] = {f: records["values"][:, i].copy()
                               for i, f in enumerate(FLOAT_FIELDS)}
    columns["attempt"] = records["attempt"].astype(np.int64)
    columns["step"] = first["step"]
    return columns


def decode_message(data: bytes) -> dict[str, Any]:
    """One message as a dict of plain Python values (floats, an int, a string)."""
    if data[:4] != ENCAPSULATION:
        raise ValueError(f"not a little-endian CDR message (header {data[:4].hex()})")
    k = len(FLOAT_FIELDS)
    floats = struct.unpack_from(f"<{k}d", data, 4)
    offset = 4 + 8 * k
    attempt, length = struct.unpack_from("<II", data, offset)
    step = data[offset + 8: offset + 8 + length - 1].decode()
    return {**dict(zip(FLOAT_FIELDS, floats, strict=True)), "attempt": attempt, "step": step}
