"""The CAN driver's profile options (``device.options``), checked once into dataclasses.

Every key is documented in docs/can.md. A bad value raises :class:`UserError` naming
``device.options.<key>``; unknown keys are refused (a typo never passes silently).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, fields, replace
from enum import StrEnum
from typing import Any

from hilo_protocol.errors import UserError

#: The joints, in the driver's array order (leg, joint) = (index // 2, index % 2).
JOINT_NAMES: tuple[str, ...] = ("left_hip", "left_knee", "right_hip", "right_knee")

#: Roles of the messages of the generic layout: (DBC message, default frame id).
DEFAULT_MESSAGES: dict[str, dict[str, Any]] = {
    "emergency_stop": {"name": "EmergencyStop", "id": 0x001},
    "control": {"name": "Control", "id": 0x010},
    "sync": {"name": "Sync", "id": 0x080},
    "fault": {"name": "Fault", "id": 0x081},
    "joint_state": {"name": "JointState", "id": 0x180},  # + joint id
    "torque_command": {"name": "TorqueCommand", "id": 0x200},  # + joint id
    "host_heartbeat": {"name": "HostHeartbeat", "id": 0x700},
    "device_heartbeat": {"name": "DeviceHeartbeat", "id": 0x701},
}
#: Roles a profile may switch off with ``null`` (the others are required).
OPTIONAL_ROLES = frozenset({"emergency_stop", "control", "sync", "fault", "host_heartbeat",
                            "device_heartbeat"})
#: For each role, the fields the driver reads or writes → the DBC signal carrying each.
DEFAULT_SIGNALS: dict[str, dict[str, str | None]] = {
    "emergency_stop": {"source": "Source"},
    "control": {"enable": "Enable", "clear_fault": "ClearFault"},
    "sync": {"counter": "Counter"},
    "fault": {"code": "Code", "joint": "JointId", "detail": "Detail"},
    "joint_state": {"angle": "Angle", "velocity": "Velocity", "torque": "Torque",
                    "counter": "Counter", "enabled": "Enabled", "faulted": "Faulted",
                    "estopped": "EStopped"},
    "torque_command": {"torque": "Torque", "counter": "Counter", "enable": "Enable"},
    "host_heartbeat": {"state": "State"},
    "device_heartbeat": {"state": "State"},
}
#: Fields a role cannot do without (the others may be mapped to ``null``).
REQUIRED_FIELDS: dict[str, frozenset[str]] = {
    "joint_state": frozenset({"angle"}),
    "torque_command": frozenset({"torque"}),
    "control": frozenset({"enable"}),
    "fault": frozenset({"code"}),
}


class Isolation(StrEnum):
    """Where the host loop runs (docs/can.md §10)."""

    auto = "auto"  # a process of its own in real time, a thread in lock-step
    thread = "thread"  # a thread of the engine's process
    process = "process"  # a process of its own, with real-time scheduling


class Pacing(StrEnum):
    """How the host loop is paced."""

    auto = "auto"  # lock-step with the simulated firmware unless realtime=true
    lockstep = "lockstep"  # the host steps the device with Sync frames, as fast as possible
    realtime = "realtime"  # the device streams at rate_hz, the host follows


@dataclass(frozen=True)
class JointIds:
    """One joint's frame ids: explicit, or ``offset`` added to the role's frame id."""

    offset: int | None = None  # the joint id (CANopen-like: state id = JointState id + offset)
    state_id: int | None = None
    command_id: int | None = None


@dataclass(frozen=True)
class MessageRole:
    """One role of the layout: the DBC message that carries it and its frame id."""

    name: str
    frame_id: int | None  # None: the DBC's own id


#: Names a packed layout's start-up frames may use for a value: the envelope's angle
#: limits (``device.limits``), converted to the signal's unit (docs/can.md §11).
LIMIT_VALUES = ("hip_min", "hip_max", "knee_min", "knee_max")
#: The fields a packed layout maps per joint, by role.
PACKED_FIELDS: dict[str, tuple[str, ...]] = {"joint_state": ("angle", "velocity", "torque"),
                                             "torque_command": ("torque",)}


@dataclass(frozen=True)
class PackedFrame:
    """One frame of a packed layout (several joints in one frame): its DBC message, frame
    id and signals — ``joint.field`` → signal for states and commands, signal → value
    (a number in the signal's unit, or one of :data:`LIMIT_VALUES`) for the sequences."""

    name: str
    frame_id: int | None  # None: the DBC's own id
    signals: dict[str, Any]


@dataclass(frozen=True)
class PackedStatus:
    """A status frame of a packed layout: the signal whose values in ``faults`` are a
    device fault (the value's DBC choice names it)."""

    name: str
    frame_id: int | None
    signal: str
    faults: tuple[int, ...]


@dataclass(frozen=True)
class PackedOptions:
    """``device.options.packed``: a layout packing several joints into one frame per
    quantity, with its start-up, enable and disable sequences (docs/can.md §11)."""

    joint_state: tuple[PackedFrame, ...]
    torque_command: tuple[PackedFrame, ...]
    cycle_end: MessageRole | None  # the last frame of a cycle: its sample is complete
    status: PackedStatus | None
    start: tuple[PackedFrame, ...]  # at connect and at every re-arm
    enable: tuple[PackedFrame, ...]  # a trial starts (live)
    disable: tuple[PackedFrame, ...]  # the end of the safe state, after zero torque


@dataclass(frozen=True)
class FirmwareFaults:
    """Faults the simulated firmware injects (for rehearsing and testing failures)."""

    drop: float = 0.0  # probability that a frame the device sends is lost
    drop_commands: float = 0.0  # probability that a frame the device receives is lost
    duplicate: float = 0.0  # probability that a frame the device sends is sent twice
    delay: float = 0.0  # probability that a frame the device sends is delayed ...
    delay_s: float = 0.0  # ... by this long
    silent_after_s: float | None = None  # device time after which the device says nothing
    error_frames: float = 0.0  # probability per tick of an error frame on the bus
    #: Every frame the device receives is handled this long after it arrived, in order
    #: (a slow device: its heartbeats meanwhile report the state before the frame).
    receive_delay_s: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class FirmwareOptions:
    """The simulated firmware node on the same bus (``simulated_firmware``)."""

    enabled: bool = True
    command_timeout_s: float = 0.1  # no torque command for this long → zero torque, fault
    host_heartbeat_timeout_s: float = 0.5  # no host heartbeat for this long → fault
    faults: FirmwareFaults = field(default_factory=FirmwareFaults)
    #: SCHED_FIFO priority of the simulated device's process when the host loop is
    #: isolated (it plays the hardware, whose timing the host's scheduling does not
    #: move); 0: normal scheduling.
    rt_priority: int = 80
    #: Which device the simulated firmware plays: ``generic`` (the generic layout, §2)
    #: or ``technaid_h3`` (the Technaid Exo-H3's protocol, §11).
    personality: str = "generic"


#: The simulated firmware's personalities (``simulated_firmware.personality``).
PERSONALITIES = ("generic", "technaid_h3")


@dataclass(frozen=True)
class CanOptions:
    """Everything under ``device.options`` for ``driver: can`` (docs/can.md)."""

    interface: str = "virtual"
    channel: str = "hilo-exo"
    bitrate: int = 1_000_000
    fd: bool = False
    data_bitrate: int | None = None
    bus_kwargs: dict[str, Any] = field(default_factory=dict)
    database: str = "exo_h3.dbc"
    joints: dict[str, JointIds] = field(default_factory=dict)  # by JOINT_NAMES
    messages: dict[str, MessageRole | None] = field(default_factory=dict)
    signals: dict[str, dict[str, str | None]] = field(default_factory=dict)
    pacing: Pacing = Pacing.auto
    connect_timeout_s: float = 1.0
    heartbeat_period_s: float = 0.1
    heartbeat_timeout_s: float = 0.5
    deadline_s: float | None = None  # None: half a period
    lockstep_wait_s: float = 0.02
    error_frame_limit: int = 20  # error frames within one second → bus error fault
    block_s: float = 1.0
    simulated_firmware: FirmwareOptions = field(default_factory=FirmwareOptions)
    isolation: Isolation = Isolation.auto
    rt_priority: int = 80  # SCHED_FIFO priority of the loop's process; 0: normal scheduling
    cpu_affinity: tuple[int, ...] | None = None  # CPUs the loop's process runs on
    lock_memory: bool = True  # mlockall in the loop's process
    sample_buffer: int = 4096  # samples the path to the engine holds; beyond, dropped
    #: Several joints per frame (the Technaid Exo-H3): replaces the per-joint
    #: ``joint_state`` and ``torque_command`` roles and ``joints`` (docs/can.md §11).
    packed: PackedOptions | None = None

    def isolated(self, realtime: bool) -> bool:
        """Whether the host loop runs in a process of its own."""
        if self.isolation == Isolation.auto:
            return not self.lockstep(realtime)
        return self.isolation == Isolation.process

    def lockstep(self, realtime: bool) -> bool:
        """Whether the host steps the device (lock-step) rather than following it."""
        if self.pacing == Pacing.auto:
            return (self.simulated_firmware.enabled and not realtime
                    and self.messages.get("sync") is not None)
        return self.pacing == Pacing.lockstep


# -- parsing ---------------------------------------------------------------------------
def _fail(key: str, what: str, value: Any) -> UserError:
    return UserError(f"device.options.{key}: must be {what}, got {value!r}")


def _number(key: str, value: Any, lo: float, hi: float, integer: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(key, f"a number in [{lo:g}, {hi:g}]", value)
    if not (math.isfinite(value) and lo <= value <= hi) or (integer and value != int(value)):
        raise _fail(key, f"{'an integer' if integer else 'a number'} in [{lo:g}, {hi:g}]", value)
    return int(value) if integer else float(value)


def frame_id(key: str, value: Any, extended: bool = True) -> int:
    """A CAN id from an int or a string such as ``"0x180"``."""
    if isinstance(value, str):
        try:
            value = int(value, 0)
        except ValueError:
            raise _fail(key, "a CAN id (e.g. 0x180)", value) from None
    return int(_number(key, value, 0, 0x1FFFFFFF if extended else 0x7FF, integer=True))


def _mapping(key: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _fail(key, "a mapping", value)
    return value


def _known(key: str, given: dict[str, Any], known: set[str] | frozenset[str]) -> None:
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise UserError(f"device.options.{key}{unknown[0]}: unknown key "
                        f"(known: {', '.join(sorted(known))})")


def _joints(value: Any) -> dict[str, JointIds]:
    given = _mapping("joints", value)
    _known("joints.", given, set(JOINT_NAMES))
    out = {}
    for index, name in enumerate(JOINT_NAMES):
        entry = given.get(name, index + 1)
        if isinstance(entry, dict):
            _known(f"joints.{name}.", entry, {"state_id", "command_id"})
            if set(entry) != {"state_id", "command_id"}:
                raise _fail(f"joints.{name}", "a joint id or {state_id, command_id}", entry)
            out[name] = JointIds(
                state_id=frame_id(f"joints.{name}.state_id", entry["state_id"]),
                command_id=frame_id(f"joints.{name}.command_id", entry["command_id"]))
        else:
            out[name] = JointIds(offset=int(_number(f"joints.{name}", entry, 0, 127,
                                                    integer=True)))
    return out


def _messages(value: Any) -> dict[str, MessageRole | None]:
    given = _mapping("messages", value)
    _known("messages.", given, set(DEFAULT_MESSAGES))
    out: dict[str, MessageRole | None] = {}
    for role, default in DEFAULT_MESSAGES.items():
        entry = given.get(role, default)
        if entry is None:
            if role not in OPTIONAL_ROLES:
                raise _fail(f"messages.{role}", "a message (it cannot be switched off)", None)
            out[role] = None
            continue
        entry = {**default, **_mapping(f"messages.{role}", entry)}
        _known(f"messages.{role}.", entry, {"name", "id"})
        if not isinstance(entry["name"], str) or not entry["name"]:
            raise _fail(f"messages.{role}.name", "a DBC message name", entry["name"])
        fid = None if entry["id"] is None else frame_id(f"messages.{role}.id", entry["id"])
        out[role] = MessageRole(entry["name"], fid)
    return out


def _signals(value: Any) -> dict[str, dict[str, str | None]]:
    given = _mapping("signals", value)
    _known("signals.", given, set(DEFAULT_SIGNALS))
    out = {}
    for role, default in DEFAULT_SIGNALS.items():
        entry = _mapping(f"signals.{role}", given.get(role, {}) or {})
        _known(f"signals.{role}.", entry, set(default))
        merged = {**default, **entry}
        for name, signal in merged.items():
            if signal is None and name in REQUIRED_FIELDS.get(role, ()):
                raise _fail(f"signals.{role}.{name}", "a DBC signal name (required)", None)
            if signal is not None and not isinstance(signal, str):
                raise _fail(f"signals.{role}.{name}", "a DBC signal name or null", signal)
        out[role] = merged
    return out


def _dataclass(cls: type, key: str, value: Any, nested: dict[str, Any] | None = None) -> Any:
    """Build a flat dataclass of numbers/bools from a mapping, checking each key."""
    given = _mapping(key.rstrip("."), value or {})
    names = {f.name for f in fields(cls)}
    _known(key, given, names)
    kwargs = {}
    for f in fields(cls):
        if f.name not in given:
            continue
        v = given[f.name]
        if nested and f.name in nested:
            kwargs[f.name] = nested[f.name](v)
        elif f.type in ("bool",):
            if not isinstance(v, bool):
                raise _fail(key + f.name, "true or false", v)
            kwargs[f.name] = v
        elif f.type in ("int",):
            kwargs[f.name] = int(_number(key + f.name, v, 0, 2**31, integer=True))
        elif v is None and "None" in str(f.type):
            kwargs[f.name] = None
        elif f.name in _PROBABILITIES:
            kwargs[f.name] = _number(key + f.name, v, 0.0, 1.0)
        else:
            lo = 1e-3 if f.name.endswith("timeout_s") else 0.0
            kwargs[f.name] = _number(key + f.name, v, lo, 3600.0)
    return cls(**kwargs)


_PROBABILITIES = {"drop", "drop_commands", "duplicate", "delay", "error_frames"}


def _firmware(value: Any) -> FirmwareOptions:
    given = dict(_mapping("simulated_firmware", value or {}))
    personality = given.pop("personality", "generic")
    if personality not in PERSONALITIES:
        raise _fail("simulated_firmware.personality", " or ".join(PERSONALITIES), personality)
    out = _dataclass(FirmwareOptions, "simulated_firmware.", given, nested={
        "faults": lambda v: _dataclass(FirmwareFaults, "simulated_firmware.faults.", v)})
    if out.rt_priority > 99:
        raise _fail("simulated_firmware.rt_priority", "an integer in [0, 99]", out.rt_priority)
    return replace(out, personality=personality)


def _packed_frame(key: str, value: Any, role: str | None) -> PackedFrame:
    """One packed frame; ``role``: joint_state/torque_command (``joint.field`` → signal),
    None for a sequence frame (signal → value)."""
    entry = _mapping(key, value)
    _known(f"{key}.", entry, {"name", "id", "signals"})
    if not isinstance(entry.get("name"), str) or not entry["name"]:
        raise _fail(f"{key}.name", "a DBC message name", entry.get("name"))
    fid = None if entry.get("id") is None else frame_id(f"{key}.id", entry["id"])
    signals = _mapping(f"{key}.signals", entry.get("signals") or {})
    for name, target in signals.items():
        if role is not None:
            joint, _, fld = str(name).partition(".")
            if joint not in JOINT_NAMES or fld not in PACKED_FIELDS[role]:
                raise _fail(f"{key}.signals.{name}", "joint.field with a joint of "
                            f"{', '.join(JOINT_NAMES)} and a field of "
                            f"{', '.join(PACKED_FIELDS[role])}", name)
            if not isinstance(target, str) or not target:
                raise _fail(f"{key}.signals.{name}", "a DBC signal name", target)
        elif not (target in LIMIT_VALUES or (isinstance(target, (int, float))
                                              and not isinstance(target, bool)
                                              and math.isfinite(target))):
            raise _fail(f"{key}.signals.{name}", f"a number or one of "
                        f"{', '.join(LIMIT_VALUES)}", target)
    return PackedFrame(entry["name"], fid, dict(signals))


def _packed_list(key: str, value: Any, role: str | None) -> tuple[PackedFrame, ...]:
    if value is None:
        return ()
    if not isinstance(value, (list, tuple)):
        raise _fail(key, "a list of frames", value)
    return tuple(_packed_frame(f"{key}[{i}]", v, role) for i, v in enumerate(value))


def _packed(value: Any, given: dict[str, Any]) -> PackedOptions | None:
    if value is None:
        return None
    for key, inner in (("joints", None), ("messages", "joint_state"),
                       ("messages", "torque_command"), ("signals", "joint_state"),
                       ("signals", "torque_command")):
        here = given.get(key)
        if here and (inner is None or (isinstance(here, dict) and inner in here)):
            name = key if inner is None else f"{key}.{inner}"
            raise UserError(f"device.options.{name}: a packed layout (device.options.packed) "
                            "replaces it; leave it out")
    entry = _mapping("packed", value)
    _known("packed.", entry, {"joint_state", "torque_command", "cycle_end", "status", "start",
                              "enable", "disable"})
    states = _packed_list("packed.joint_state", entry.get("joint_state"), "joint_state")
    commands = _packed_list("packed.torque_command", entry.get("torque_command"),
                            "torque_command")
    for role, frames, fld in (("joint_state", states, "angle"),
                              ("torque_command", commands, "torque")):
        mapped = {k for f in frames for k in f.signals}
        missing = [j for j in JOINT_NAMES if f"{j}.{fld}" not in mapped]
        if missing:
            raise _fail(f"packed.{role}", f"frames mapping {fld} of every joint (missing: "
                        f"{', '.join(missing)})", [f.name for f in frames])
    cycle_end = None
    if entry.get("cycle_end") is not None:
        c = _mapping("packed.cycle_end", entry["cycle_end"])
        _known("packed.cycle_end.", c, {"name", "id"})
        if not isinstance(c.get("name"), str) or not c["name"]:
            raise _fail("packed.cycle_end.name", "a DBC message name", c.get("name"))
        cycle_end = MessageRole(c["name"], None if c.get("id") is None else frame_id(
            "packed.cycle_end.id", c["id"]))
    status = None
    if entry.get("status") is not None:
        st = _mapping("packed.status", entry["status"])
        _known("packed.status.", st, {"name", "id", "signal", "faults"})
        for k in ("name", "signal"):
            if not isinstance(st.get(k), str) or not st[k]:
                raise _fail(f"packed.status.{k}", "a DBC name", st.get(k))
        faults = st.get("faults") or []
        if not isinstance(faults, (list, tuple)):
            raise _fail("packed.status.faults", "a list of values", faults)
        status = PackedStatus(st["name"], None if st.get("id") is None else frame_id(
            "packed.status.id", st["id"]), st["signal"], tuple(
            int(_number("packed.status.faults", v, 0, 2**32, integer=True)) for v in faults))
    return PackedOptions(
        states, commands, cycle_end, status,
        _packed_list("packed.start", entry.get("start"), None),
        _packed_list("packed.enable", entry.get("enable"), None),
        _packed_list("packed.disable", entry.get("disable"), None))


def parse_options(options: dict[str, Any], rate_hz: float) -> CanOptions:
    """Check ``device.options`` of a CAN profile and return them as :class:`CanOptions`."""
    given = copy.deepcopy(dict(options))
    if "error_rate_cutoff_hz" in given:
        raise UserError("device.options.error_rate_cutoff_hz: moved to "
                        "controller.error_rate_cutoff_hz (one controller for every device)")
    _known("", given, {f.name for f in fields(CanOptions)})
    d = CanOptions()
    get = given.get
    for key in ("interface", "channel", "database"):
        if not isinstance(get(key, getattr(d, key)), str) or not get(key, getattr(d, key)):
            raise _fail(key, "a non-empty string", get(key))
    fd = get("fd", False)
    if not isinstance(fd, bool):
        raise _fail("fd", "true or false", fd)
    try:
        pacing = Pacing(get("pacing", "auto"))
    except ValueError:
        raise _fail("pacing", "auto, lockstep or realtime", get("pacing")) from None
    try:
        isolation = Isolation(get("isolation", "auto"))
    except ValueError:
        raise _fail("isolation", "auto, thread or process", get("isolation")) from None
    lock_memory = get("lock_memory", True)
    if not isinstance(lock_memory, bool):
        raise _fail("lock_memory", "true or false", lock_memory)
    cpus = get("cpu_affinity")
    if cpus is not None:
        if not isinstance(cpus, (list, tuple)) or not cpus:
            raise _fail("cpu_affinity", "a list of CPU numbers, or null", cpus)
        cpus = tuple(int(_number("cpu_affinity", c, 0, 4095, integer=True)) for c in cpus)
    period = 1.0 / rate_hz
    deadline = get("deadline_s")
    out = CanOptions(
        interface=get("interface", d.interface), channel=str(get("channel", d.channel)),
        bitrate=int(_number("bitrate", get("bitrate", d.bitrate), 1e4, 8e6, integer=True)),
        fd=fd,
        data_bitrate=None if get("data_bitrate") is None else int(
            _number("data_bitrate", get("data_bitrate"), 1e4, 1.6e7, integer=True)),
        bus_kwargs=_mapping("bus_kwargs", get("bus_kwargs", {}) or {}),
        database=get("database", d.database),
        joints=_joints(get("joints", {}) or {}),
        messages=_messages(get("messages", {}) or {}),
        signals=_signals(get("signals", {}) or {}),
        pacing=pacing,
        connect_timeout_s=_number("connect_timeout_s", get("connect_timeout_s", 1.0), 0.01, 60),
        heartbeat_period_s=_number("heartbeat_period_s", get("heartbeat_period_s", 0.1),
                                   0.001, 10),
        heartbeat_timeout_s=_number("heartbeat_timeout_s", get("heartbeat_timeout_s", 0.5),
                                    0.002, 60),
        deadline_s=None if deadline is None else _number("deadline_s", deadline, 1e-5, period),
        lockstep_wait_s=_number("lockstep_wait_s", get("lockstep_wait_s", 0.02), 1e-4, 1.0),
        error_frame_limit=int(_number("error_frame_limit", get("error_frame_limit", 20), 1,
                                      1e6, integer=True)),
        block_s=_number("block_s", get("block_s", 1.0), period, 60.0),
        simulated_firmware=_firmware(get("simulated_firmware", {})),
        isolation=isolation,
        rt_priority=int(_number("rt_priority", get("rt_priority", 80), 0, 99, integer=True)),
        cpu_affinity=cpus, lock_memory=lock_memory,
        sample_buffer=int(_number("sample_buffer", get("sample_buffer", 4096), 16, 1 << 24,
                                  integer=True)),
        packed=_packed(get("packed"), given),
    )
    if out.heartbeat_timeout_s <= out.heartbeat_period_s:
        raise _fail("heartbeat_timeout_s", f"> heartbeat_period_s={out.heartbeat_period_s}",
                    out.heartbeat_timeout_s)
    if pacing == Pacing.lockstep and out.messages["sync"] is None:
        raise _fail("pacing", "auto or realtime when messages.sync is null (lock-step "
                    "steps the device with Sync frames)", pacing.value)
    return out
