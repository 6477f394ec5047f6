"""The CAN message layout: a DBC database (read with cantools) bound to the profile's roles.

The profile names, for each *role* (joint state, torque command, control, ...), the DBC
message that carries it and its frame id, and for each field the driver reads or writes
the DBC signal that holds it (docs/can.md). Scaling, offsets, bit positions and byte
order come from the DBC; units are converted to the driver's SI units from the signal's
unit string (``rad``/``deg``, ``rad/s``/``deg/s``, ``Nm``/``mNm``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import can
import cantools
import numpy as np
from cantools.database.can import Database

from hilo_protocol.drivers.can.options import JOINT_NAMES, CanOptions
from hilo_protocol.drivers.can.packed import PackedLayout, signal_range
from hilo_protocol.errors import UserError
from hilo_protocol.resources import devices_dir

#: Unit strings of a DBC signal → factor to the driver's SI unit.
UNIT_FACTORS: dict[str, float] = {
    "": 1.0, "rad": 1.0, "deg": math.pi / 180, "°": math.pi / 180,
    "rad/s": 1.0, "deg/s": math.pi / 180, "°/s": math.pi / 180,
    "Nm": 1.0, "N.m": 1.0, "N·m": 1.0, "mNm": 1e-3,
}
#: Roles with one frame per joint.
PER_JOINT = frozenset({"joint_state", "torque_command"})
#: Fault codes of the generic layout (a DBC's own choices take precedence).
FAULT_CODES = {1: "COMMAND_TIMEOUT", 2: "HOST_HEARTBEAT_TIMEOUT", 3: "ANGLE_LIMIT",
               4: "OVER_TORQUE", 5: "EMERGENCY_STOP", 6: "INTERNAL"}
#: Heartbeat states of the generic layout.
HOST_STATES = {"disarmed": 0, "armed": 1, "faulted": 2}
DEVICE_STATES = {0: "disabled", 1: "enabled", 2: "faulted", 3: "estopped"}


@dataclass(frozen=True)
class JointState:
    """One decoded joint-state frame, SI units (rad, rad/s, Nm)."""

    joint: int  # index in JOINT_NAMES
    angle: float
    velocity: float | None
    torque: float | None
    counter: int | None
    enabled: bool | None
    faulted: bool
    estopped: bool


class Codec:
    """One role: its DBC message, frame ids and the signal behind each field."""

    def __init__(self, role: str, message: Any, frame_ids: list[int],
                 fields: dict[str, str | None], fd: bool) -> None:
        self.role = role
        self.message = message
        self.frame_ids = frame_ids
        self.extended = bool(message.is_extended_frame)
        self.fd = fd
        self.signals: dict[str, tuple[str, float]] = {}
        for name, signal_name in fields.items():
            if signal_name is None:
                continue
            try:
                signal = message.get_signal_by_name(signal_name)
            except KeyError:
                raise UserError(f"device.options.signals.{role}.{name}: message "
                                f"{message.name} has no signal {signal_name!r} (it has "
                                f"{', '.join(s.name for s in message.signals)})") from None
            unit = (signal.unit or "").strip()
            if unit not in UNIT_FACTORS:
                raise UserError(f"device.options.database: signal {message.name}.{signal_name} "
                                f"has unit {unit!r}; known units: {', '.join(UNIT_FACTORS)}")
            self.signals[name] = (signal_name, UNIT_FACTORS[unit])
        self.template: dict[str, float] = {}  # unmapped signals: zero, or nearest to it
        for s in message.signals:
            lo, hi = signal_range(s)
            self.template[s.name] = min(max(0.0, lo), hi)

    def has(self, field: str) -> bool:
        """Whether the profile maps ``field`` to a signal."""
        return field in self.signals

    def range(self, field: str) -> tuple[float, float]:
        """The SI range a field's signal can carry."""
        name, factor = self.signals[field]
        lo, hi = signal_range(self.message.get_signal_by_name(name))
        return lo * factor, hi * factor

    def modulus(self, field: str) -> int:
        """2**bits of a counter field."""
        return 2 ** self.message.get_signal_by_name(self.signals[field][0]).length

    def encode(self, values: dict[str, float], index: int = 0) -> can.Message:
        """A frame carrying ``values`` (SI) on the ``index``-th frame id of the role."""
        data = dict(self.template)
        for field, value in values.items():
            if field in self.signals:
                name, factor = self.signals[field]
                data[name] = value / factor
        payload = self.message.encode(data, scaling=True, padding=True, strict=False)
        return can.Message(arbitration_id=self.frame_ids[index], data=payload,
                           is_extended_id=self.extended, is_fd=self.fd)

    def decode(self, data: bytes | bytearray) -> dict[str, float]:
        """The mapped fields of a frame, SI units."""
        raw = self.message.decode(bytes(data), decode_choices=False, scaling=True)
        return {field: float(raw[name]) * factor for field, (name, factor) in
                self.signals.items() if name in raw}


def resolve_database(name: str) -> Path:
    """The DBC file: absolute, else relative to the working folder, else shipped."""
    path = Path(name).expanduser()
    for candidate in (path, Path.cwd() / path, devices_dir() / path):
        if candidate.is_file():
            return candidate
    raise UserError(f"device.options.database: {name!r} not found (looked in the working "
                    f"folder and {devices_dir()})")


class Layout:
    """Every role's codec, and the routing of received frame ids to roles and joints."""

    def __init__(self, options: CanOptions, limits: Any) -> None:
        self.path = resolve_database(options.database)
        try:
            db = cantools.database.load_file(str(self.path), strict=True)
        except Exception as exc:  # cantools raises many types for a malformed file
            raise UserError(f"device.options.database: {self.path} is not a readable "
                            f"message database ({' '.join(str(exc).split())})") from None
        # a message database (DBC, KCD, SYM, ARXML): load_file returns a diagnostics one
        # only for a .cdd file, which has no messages
        self.db = cast(Database, db)
        self.codecs: dict[str, Codec | None] = {}
        #: A packed layout (several joints per frame, docs/can.md §11), or None.
        self.packed: PackedLayout | None = None
        if options.packed is not None:
            self.packed = PackedLayout(options.packed, db, UNIT_FACTORS, limits, options.fd)
        for role, spec in options.messages.items():
            if spec is None or (self.packed is not None and role in PER_JOINT):
                self.codecs[role] = None
                continue
            try:
                message = self.db.get_message_by_name(spec.name)
            except KeyError:
                raise UserError(f"device.options.messages.{role}.name: {self.path.name} has "
                                f"no message {spec.name!r}") from None
            base = message.frame_id if spec.frame_id is None else spec.frame_id
            ids = _joint_ids(options, role, base) if role in PER_JOINT else [base]
            self.codecs[role] = Codec(role, message, ids, options.signals[role], options.fd)
        self.route: dict[tuple[int, bool], tuple[str, int | None]] = {}
        for role, codec in self.codecs.items():
            if codec is None:
                continue
            for index, fid in enumerate(codec.frame_ids):
                key = (fid, codec.extended)
                if key in self.route:
                    other = self.route[key][0]
                    raise UserError(f"device.options.messages.{role}: frame id {fid:#x} is "
                                    f"also used by {other}")
                self.route[key] = (role, index if role in PER_JOINT else None)
        if self.packed is not None:
            self._route_packed(self.packed)
        self._check_limits(limits)
        state = self.codecs.get("joint_state")
        self.counter_modulus = state.modulus("counter") if state is not None and state.has(
            "counter") else None
        codes = self.codecs["fault"]
        choices = {}
        if codes is not None and codes.has("code"):
            signal = codes.message.get_signal_by_name(codes.signals["code"][0])
            choices = {int(k): str(v) for k, v in (signal.choices or {}).items()}
        self.fault_codes = choices or FAULT_CODES
        #: The joint id each joint goes by in Fault.JointId (its id, or its index + 1).
        self.joint_ids = [j.offset if j.offset is not None else i + 1
                          for i, j in enumerate(options.joints[n] for n in JOINT_NAMES)]

    def _route_packed(self, packed: PackedLayout) -> None:
        for key in packed.received:
            if key in self.route:
                raise UserError(f"device.options.packed: frame id {key[0]:#x} is also used "
                                f"by {self.route[key][0]}")
            self.route[key] = ("packed", None)
        for key in packed.sent_ids:
            if key in self.route:
                raise UserError(f"device.options.packed: frame id {key[0]:#x} the host sends "
                                f"is also one it receives ({self.route[key][0]})")

    def state_has(self, field: str) -> bool:
        """Whether the device's joint states carry ``field`` (enabled, counter, ...)."""
        if self.packed is not None:
            return field in self.packed.state_fields()
        return self.joint_state.has(field)

    def decode_packed(self, msg: can.Message) -> tuple[list[JointState], str | None]:
        """A packed layout's frame: the joint states of the cycle it completed (none if it
        did not), and the fault its status reports (None: none)."""
        assert self.packed is not None
        joints, fault = self.packed.receive(msg)
        return [JointState(joint=j, angle=f["angle"], velocity=f.get("velocity"),
                           torque=f.get("torque"), counter=None, enabled=None,
                           faulted=False, estopped=False) for j, f in joints], fault

    def start_frames(self) -> list[can.Message]:
        """Frames the device needs before it streams (a packed layout's ``start``: at
        connect and at every re-arm); none for the generic layout."""
        return self.packed.sequence("start") if self.packed is not None else []

    def control_frames(self, enable: bool, clear_fault: bool = False) -> list[can.Message]:
        """Enable or disable the device: ``Control`` (none if the profile has none), or a
        packed layout's ``enable`` / ``disable`` frames."""
        if self.packed is not None:
            return self.packed.sequence("enable" if enable else "disable")
        control = self.frame("control", enable=float(enable), clear_fault=float(clear_fault))
        return [] if control is None else [control]

    def joint_of_id(self, joint_id: int) -> str:
        """The joint's name for a ``Fault.JointId`` (0: the whole device)."""
        if joint_id in self.joint_ids:
            return JOINT_NAMES[self.joint_ids.index(joint_id)]
        return "device" if joint_id == 0 else f"joint id {joint_id}"

    @property
    def joint_state(self) -> Codec:
        """The joint-state codec (required)."""
        codec = self.codecs["joint_state"]
        assert codec is not None
        return codec

    @property
    def torque_command(self) -> Codec:
        """The torque-command codec (required)."""
        codec = self.codecs["torque_command"]
        assert codec is not None
        return codec

    def _check_limits(self, limits: Any) -> None:
        if self.packed is not None:
            self._check_packed_limits(self.packed, limits)
            return
        codec = self.torque_command
        zero = codec.decode(codec.encode({"torque": 0.0}).data)["torque"]
        if zero != 0.0:  # the safe state is a torque command of exactly zero (docs/can.md §4)
            raise UserError(f"device.options.database: {codec.message.name}."
                            f"{codec.signals['torque'][0]} cannot carry exactly 0 Nm (it "
                            f"decodes as {zero:g} Nm); the safe state needs zero torque")
        lo, hi = self.torque_command.range("torque")
        if not (lo <= -limits.max_torque and limits.max_torque <= hi):
            raise UserError(f"device.limits.max_torque_nm: {limits.max_torque:g} Nm is more "
                            f"than {self.torque_command.message.name}."
                            f"{self.torque_command.signals['torque'][0]} can carry "
                            f"([{lo:g}, {hi:g}] Nm)")
        lo, hi = self.joint_state.range("angle")
        for key, (a, b) in (("hip_angle_deg", limits.hip_angle),
                            ("knee_angle_deg", limits.knee_angle)):
            if not (lo < a and b < hi):  # a saturated reading must read as out of range
                raise UserError(f"device.limits.{key}: [{math.degrees(a):g}, "
                                f"{math.degrees(b):g}]° reaches the end of what the angle "
                                f"signal can carry ([{math.degrees(lo):.1f}, "
                                f"{math.degrees(hi):.1f}]°)")

    def _check_packed_limits(self, packed: PackedLayout, limits: Any) -> None:
        zero = [c.decode(c.encode_si({k: 0.0 for k in c.signals}).data) for c in packed.commands]
        if any(v != 0.0 for d in zero for v in d.values()):
            raise UserError("device.options.database: a torque signal of the packed layout "
                            "cannot carry exactly 0 Nm; the safe state needs zero torque")
        lo, hi = packed.range("torque_command", "torque")
        if not (lo <= -limits.max_torque and limits.max_torque <= hi):
            raise UserError(f"device.limits.max_torque_nm: {limits.max_torque:g} Nm is more "
                            f"than the packed torque signals can carry ([{lo:g}, {hi:g}] Nm)")
        lo, hi = packed.range("joint_state", "angle")
        for key, (a, b) in (("hip_angle_deg", limits.hip_angle),
                            ("knee_angle_deg", limits.knee_angle)):
            if not (lo < a and b < hi):
                raise UserError(f"device.limits.{key}: [{math.degrees(a):g}, "
                                f"{math.degrees(b):g}]° reaches the end of what the angle "
                                f"signals can carry ([{math.degrees(lo):.1f}, "
                                f"{math.degrees(hi):.1f}]°)")
        for which in ("start", "enable", "disable"):
            packed.sequence(which)  # every value fits its signal (one line if not)

    # -- frames ------------------------------------------------------------------------
    def decode_joint_state(self, msg: can.Message, joint: int) -> JointState:
        """Decode one joint-state frame."""
        f = self.joint_state.decode(msg.data)
        counter = f.get("counter")
        enabled = f.get("enabled")
        return JointState(
            joint=joint, angle=f["angle"], velocity=f.get("velocity"), torque=f.get("torque"),
            counter=None if counter is None else int(counter),
            enabled=None if enabled is None else bool(enabled),
            faulted=bool(f.get("faulted", 0.0)), estopped=bool(f.get("estopped", 0.0)))

    def torque_frames(self, torque: np.ndarray, counter: int | None, enable: bool
                      ) -> list[can.Message]:
        """One torque command per joint; ``torque`` is (2 legs, 2 joints) Nm."""
        if self.packed is not None:  # no counter, no enable bit: zero torque is the safe one
            return self.packed.torque_frames(torque)
        flat = np.asarray(torque, dtype=float).reshape(4)
        codec = self.torque_command
        extra = {"enable": 1.0 if enable else 0.0}
        if counter is not None:
            extra["counter"] = float(counter % codec.modulus("counter")) if codec.has(
                "counter") else 0.0
        return [codec.encode({"torque": float(flat[j]), **extra}, j) for j in range(4)]

    def safe_state_frames(self, counter: int | None) -> list[can.Message]:
        """The safe state on the wire: ``TorqueCommand(Torque=0, Enable=0)`` per joint, then
        ``Control(Enable=0)`` if the profile has it (a packed layout: its zero-torque
        command frames, then its ``disable`` frames).

        The torque frames carry ``counter`` — the Counter of the last joint state heard — so
        even a device that checks the counter of every command finds them current; the
        device contract (docs/can.md §4) is that it applies them whatever the counter.
        """
        frames = self.torque_frames(np.zeros((2, 2)), counter, enable=False)
        return [*frames, *self.control_frames(enable=False)]

    def frame(self, role: str, **values: float) -> can.Message | None:
        """A frame of an optional single-frame role (None if the profile has none)."""
        codec = self.codecs.get(role)
        return None if codec is None else codec.encode(values)

    def joint_name(self, joint: int) -> str:
        """``left_hip``, ... for a joint index."""
        return JOINT_NAMES[joint]


def is_safe_state_command(fields: dict[str, float]) -> bool:
    """Whether a decoded torque command asks for zero torque (``Enable`` = 0, or
    ``Torque`` = 0): the device applies it whatever its ``Counter`` and state.

    This holds on every profile — the torque is a required field, so a zero-torque
    command exists even where the profile maps ``Enable`` or ``Counter`` to ``null``.
    """
    return fields.get("enable", 1.0) == 0.0 or fields.get("torque", 0.0) == 0.0


def _joint_ids(options: CanOptions, role: str, base: int) -> list[int]:
    ids = []
    for name in JOINT_NAMES:
        j = options.joints[name]
        if j.offset is not None:
            ids.append(base + j.offset)
        else:
            explicit = j.state_id if role == "joint_state" else j.command_id
            assert explicit is not None
            ids.append(explicit)
    return ids
