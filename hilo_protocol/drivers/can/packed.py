"""Packed layouts: several joints in one frame per quantity (the Technaid Exo-H3).

The generic layout has one joint-state frame and one torque command per joint. A packed
layout (``device.options.packed``, docs/can.md §11) instead declares, per quantity, the
frames that carry it and which signal holds which joint's field — e.g. the H3's
``RightLegAngle`` (id 50) carries the right hip's and knee's angles. A cycle's frames are
assembled into one :class:`~hilo_protocol.drivers.can.layout.JointState` per joint when
the cycle's last frame (``cycle_end``) arrives, or when every state frame of the cycle is
in; the host loop then handles them exactly as the generic layout's frames (a packed
device has no sample counter, so samples are grouped by arrival). Commands are one frame
(or a few) for all joints. The profile also declares the frames the device needs at
start-up (e.g. its communication mode and accepted angles, which may name the envelope's
limits), to enable torque control and to disable the motors — the end of every safe
state, after the zero-torque frames.
"""

from __future__ import annotations

import math
from typing import Any

import can
import numpy as np

from hilo_protocol.drivers.can.options import JOINT_NAMES, PackedFrame, PackedOptions
from hilo_protocol.errors import UserError

#: Unit strings of an angle signal → degrees per unit (for start-up values of the limits).
_ANGLE_UNITS = {"deg": 1.0, "°": 1.0, "rad": 180.0 / math.pi}


class PackedCodec:
    """One packed frame: its DBC message, id and the signal behind each mapped key."""

    def __init__(self, key: str, spec: PackedFrame, db: Any, unit_factors: dict[str, float],
                 fd: bool, sequence: bool = False) -> None:
        """``sequence``: the spec maps signal → value (else key → signal)."""
        try:
            self.message = db.get_message_by_name(spec.name)
        except KeyError:
            raise UserError(f"device.options.{key}.name: the database has no message "
                            f"{spec.name!r}") from None
        self.frame_id = self.message.frame_id if spec.frame_id is None else spec.frame_id
        self.extended = bool(self.message.is_extended_frame)
        self.fd = fd
        self.spec = spec
        names = {s.name for s in self.message.signals}
        self.signals: dict[str, tuple[str, float]] = {}  # key → (signal, SI per unit)
        for name, target in spec.signals.items():
            signal_name = str(name) if sequence else str(target)
            if signal_name not in names:
                raise UserError(f"device.options.{key}.signals.{name}: message "
                                f"{spec.name} has no signal {signal_name!r} (it has "
                                f"{', '.join(sorted(names))})")
            unit = (self.message.get_signal_by_name(signal_name).unit or "").strip()
            if not sequence and unit not in unit_factors:
                raise UserError(f"device.options.database: signal {spec.name}.{signal_name} "
                                f"has unit {unit!r}; known units: {', '.join(unit_factors)}")
            self.signals[str(name)] = (signal_name, unit_factors.get(unit, 1.0))
        self.template = {s.name: _nearest_zero(s) for s in self.message.signals}

    def range(self, key: str) -> tuple[float, float]:
        """The SI range the signal behind ``key`` can carry."""
        name, factor = self.signals[key]
        lo, hi = signal_range(self.message.get_signal_by_name(name))
        return lo * factor, hi * factor

    def encode_si(self, values: dict[str, float]) -> can.Message:
        """A frame with the mapped keys' SI values, rounded to the signal's resolution."""
        data = dict(self.template)
        for key, value in values.items():
            if key in self.signals:
                name, factor = self.signals[key]
                data[name] = _quantise(self.message.get_signal_by_name(name), value / factor)
        return self._frame(data)

    def encode_physical(self, values: dict[str, float]) -> can.Message:
        """A frame with signal values in the DBC's own units."""
        return self._frame({**self.template, **values})

    def _frame(self, data: dict[str, float]) -> can.Message:
        payload = self.message.encode(data, scaling=True, padding=True, strict=False)
        return can.Message(arbitration_id=self.frame_id, data=payload,
                           is_extended_id=self.extended, is_fd=self.fd)

    def decode(self, data: bytes | bytearray) -> dict[str, float]:
        """The mapped keys' values, SI units."""
        raw = self.message.decode(bytes(data), decode_choices=False, scaling=True)
        return {key: float(raw[name]) * factor for key, (name, factor) in
                self.signals.items() if name in raw}


def signal_range(signal: Any) -> tuple[float, float]:
    """What a signal can carry: its declared [min|max], within its bit range."""
    bits = signal.length
    raw_lo, raw_hi = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signal.is_signed else (
        0, 2**bits - 1)
    a, b = raw_lo * signal.scale + signal.offset, raw_hi * signal.scale + signal.offset
    lo, hi = min(a, b), max(a, b)
    if signal.minimum is not None and signal.maximum is not None and (
            signal.minimum < signal.maximum):
        lo, hi = max(lo, signal.minimum), min(hi, signal.maximum)
    return lo, hi


def _nearest_zero(signal: Any) -> float:
    lo, hi = signal_range(signal)
    return min(max(0.0, lo), hi)


def _quantise(signal: Any, physical: float) -> float:
    """``physical`` rounded to the signal's resolution and kept within its range."""
    lo, hi = signal_range(signal)
    steps = round((physical - signal.offset) / signal.scale)
    return min(max(steps * signal.scale + signal.offset, lo), hi)


class PackedLayout:
    """A packed layout's frames: decoding a cycle's states, encoding commands and the
    start-up, enable and disable sequences."""

    def __init__(self, options: PackedOptions, db: Any, unit_factors: dict[str, float],
                 limits: Any, fd: bool) -> None:
        def codecs(key: str, frames: tuple[PackedFrame, ...], sequence: bool = True
                   ) -> list[PackedCodec]:
            return [PackedCodec(f"{key}[{i}]", f, db, unit_factors, fd, sequence)
                    for i, f in enumerate(frames)]

        self.states = codecs("packed.joint_state", options.joint_state, False)
        self.commands = codecs("packed.torque_command", options.torque_command, False)
        self.start = codecs("packed.start", options.start)
        self.enable = codecs("packed.enable", options.enable)
        self.disable = codecs("packed.disable", options.disable)
        self.cycle_end_id: int | None = None
        cycle_end_key = None
        if options.cycle_end is not None:
            end = PackedCodec("packed.cycle_end", PackedFrame(
                options.cycle_end.name, options.cycle_end.frame_id, {}), db, unit_factors, fd)
            self.cycle_end_id = end.frame_id
            cycle_end_key = (end.frame_id, end.extended)
        self.status: PackedCodec | None = None
        self.status_faults: dict[int, str] = {}
        if options.status is not None:
            st = options.status
            self.status = PackedCodec("packed.status", PackedFrame(
                st.name, st.frame_id, {"state": st.signal}), db, unit_factors, fd)
            signal = self.status.message.get_signal_by_name(st.signal)
            choices = {int(k): str(v) for k, v in (signal.choices or {}).items()}
            self.status_faults = {v: choices.get(v, f"state {v}") for v in st.faults}
        self.limits = limits
        #: Every frame id the host receives → its codecs (states, status, cycle end).
        self.received: dict[tuple[int, bool], list[PackedCodec]] = {}
        for codec in [*self.states, *([self.status] if self.status else [])]:
            self.received.setdefault((codec.frame_id, codec.extended), []).append(codec)
        if cycle_end_key is not None:
            self.received.setdefault(cycle_end_key, [])
        self.sent_ids = {(c.frame_id, c.extended) for c in [
            *self.commands, *self.start, *self.enable, *self.disable]}
        self._fields: dict[int, dict[str, float]] = {}
        self._heard: set[int] = set()
        self._last: dict[int, dict[str, float]] = {j: {} for j in range(4)}

    def state_fields(self) -> set[str]:
        """The per-joint fields the state frames carry (angle, velocity, torque)."""
        return {k.partition(".")[2] for c in self.states for k in c.signals}

    def range(self, role: str, fld: str) -> tuple[float, float]:
        """The SI range every joint's ``fld`` can carry (the narrowest)."""
        codecs = self.states if role == "joint_state" else self.commands
        ranges = [c.range(k) for c in codecs for k in c.signals if k.endswith(f".{fld}")]
        return max(r[0] for r in ranges), min(r[1] for r in ranges)

    # -- the host's side ----------------------------------------------------------------
    def receive(self, msg: can.Message) -> tuple[list[tuple[int, dict[str, float]]],
                                                 str | None]:
        """Take one received frame: the cycle's joints (index, SI fields) if it completed
        a cycle, and the name of a fault the status reports (None: none)."""
        key = (msg.arbitration_id, msg.is_extended_id)
        fault = None
        for codec in self.received.get(key, []):
            values = codec.decode(msg.data)
            if codec is self.status:
                state = int(values.get("state", 0))
                fault = self.status_faults.get(state)
                continue
            self._heard.add(id(codec))
            for k, v in values.items():
                joint_name, _, fld = k.partition(".")
                self._fields.setdefault(JOINT_NAMES.index(joint_name), {})[fld] = v
        complete = (msg.arbitration_id == self.cycle_end_id if self.cycle_end_id is not None
                    else len(self._heard) == len(self.states))
        if not complete or not self._fields:
            return [], fault
        out = []
        for joint, fields in sorted(self._fields.items()):
            merged = {**self._last[joint], **fields}
            self._last[joint] = merged
            if "angle" in merged:
                out.append((joint, merged))
        self._fields, self._heard = {}, set()
        return out, fault

    def torque_frames(self, torque: np.ndarray) -> list[can.Message]:
        """The command frames for (2 legs, 2 joints) Nm."""
        flat = np.asarray(torque, dtype=float).reshape(4)
        values = {f"{name}.torque": float(flat[j]) for j, name in enumerate(JOINT_NAMES)}
        return [c.encode_si(values) for c in self.commands]

    def sequence(self, which: str) -> list[can.Message]:
        """The ``start``, ``enable`` or ``disable`` frames, in the profile's order."""
        return [self._sequence_frame(c) for c in getattr(self, which)]

    def _sequence_frame(self, codec: PackedCodec) -> can.Message:
        values = {}
        for key, value in codec.spec.signals.items():
            name = codec.signals[str(key)][0]
            signal = codec.message.get_signal_by_name(name)
            if isinstance(value, str):  # an envelope limit, rounded inwards
                deg = math.degrees(self._limit(value))
                per = _ANGLE_UNITS.get((signal.unit or "").strip())
                if per is None:
                    raise UserError(f"device.options.packed: {codec.message.name}.{name} "
                                    f"takes {value}, but its unit {signal.unit!r} is not "
                                    "an angle (deg or rad)")
                physical = deg / per
                steps = (physical - signal.offset) / signal.scale
                steps = math.ceil(steps - 1e-9) if value.endswith("min") else math.floor(
                    steps + 1e-9)
                physical = steps * signal.scale + signal.offset
                lo, hi = signal_range(signal)
                if not lo <= physical <= hi:
                    raise UserError(f"device.limits: {value} ({deg:g}°) does not fit "
                                    f"{codec.message.name}.{name} ([{lo:g}, {hi:g}])")
                values[name] = physical
            else:
                values[name] = float(value)
        return codec.encode_physical(values)

    def _limit(self, name: str) -> float:
        joint, _, end = name.partition("_")
        lo, hi = self.limits.hip_angle if joint == "hip" else self.limits.knee_angle
        return lo if end == "min" else hi
