"""The simulated firmware's Technaid Exo-H3 personality (``personality: technaid_h3``).

It speaks the H3's CAN protocol as Technaid's public ROS hardware interface describes it
(docs/can.md §11), from the DBC's published message names and ids — not through the
profile's mapping, so the host's packed layout is checked against the device's protocol,
not against itself — and drives the same virtual participant as the generic firmware (it
is a :class:`~hilo_protocol.drivers.can.firmware.SimulatedFirmware`: the participant, its
walks, days, rests, faults injected and the command timeout are that class's).

The device's side, as simulated:

* ``CommunicationMode`` (85) with mode 3 starts the high-resolution stream: each period
  the leg angles (50, 51), velocities (52, 53), joint torques (54, 55), motor torques
  (56, 57), foot switches (58) and the exoskeleton state (59, the cycle's last frame,
  with the run time). Mode 0 stops it; the low-resolution mode (1) is not simulated (the
  device stays silent and the host's state timeout says so). A ``CommunicationMode``
  frame also clears a latched fault (this personality's re-arm; the host re-sends its
  start-up frames at every re-arm).
* ``ControlType`` (71): a joint in torque control (3) applies the last
  ``TorqueSetpoint`` (73, whole Nm); any other type applies none. The device is enabled
  while one of the four driven joints is in torque control; all of them out of it ends
  the walk (the generic firmware's disable).
* ``MinAnglesAccepted`` (75) and ``MaxAnglesAccepted`` (80): the firmware's own limits;
  a driven joint outside them latches a fault (zero torque on every joint).
* A latched fault (its own limits, a torque above the limit, the command timeout, the
  host gone silent, the emergency-stop button) is reported in the state frame as the
  joint's failure (21-26), or as "all joints blocked" (19) for the whole device.
* Lock-step: ``SimSync`` (0x7E0) — a SIMULATOR-ONLY frame, not part of the H3's
  protocol (the real H3 streams at 100 Hz) — steps the device one period, as ``Sync``
  steps the generic firmware. The H3 has no sample counter: the host's samples are
  grouped by arrival.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any, cast

import can
import numpy as np

from hilo_protocol.drivers.can.firmware import EMERGENCY_STOP, SimulatedFirmware
from hilo_protocol.drivers.can.layout import Layout
from hilo_protocol.drivers.can.personality import H3_MESSAGES, check_personality

log = logging.getLogger(__name__)

#: The H3's joint order on the wire (right hip, knee, ankle, left hip, knee, ankle) →
#: the driver's joint index (left hip, left knee, right hip, right knee); ankles: None.
H3_TO_JOINT: tuple[int | None, ...] = (2, 3, None, 0, 1, None)
#: The driver's joint index → the H3's.
JOINT_TO_H3 = (3, 4, 0, 1)
#: Per-joint signal names of the six-joint command frames, in the H3's order.
H3_JOINTS = ("RightHip", "RightKnee", "RightAnkle", "LeftHip", "LeftKnee", "LeftAnkle")
#: ControlType values (h3_definition's SelectControlType).
MOTOR_DISABLED, TORQUE_CONTROL = 0, 3
#: CommunicationMode: transmission stopped, high resolution.
MODE_STOPPED, MODE_HIGH_RESOLUTION = 0, 3
#: Exo state: all joints blocked; a joint's failure is FAILURE_BASE + its H3 index.
ALL_JOINTS_BLOCKED, FAILURE_BASE = 19, 21
#: The firmware's limits latch this (the generic firmware's ANGLE_LIMIT code).
ANGLE_LIMIT = 3

_RECEIVED = H3_MESSAGES[:6]
_LEGS = (("Right", (2, 3)), ("Left", (0, 1)))  # leg prefix → its (hip, knee) joint indices


class TechnaidH3Firmware(SimulatedFirmware):
    """The H3 on the bus (see the module docstring)."""

    def __init__(self, layout: Layout, bus: can.BusABC, **kwargs: Any) -> None:
        check_personality("technaid_h3", layout)
        super().__init__(layout, bus, **kwargs)
        db = layout.db
        self.messages = {m.name: m for m in db.messages}
        self.h3_route = {self.messages[name].frame_id: name for name in _RECEIVED}
        self.mode = MODE_STOPPED
        self.control_type = np.zeros(6, dtype=int)
        self.setpoint = np.zeros(6)
        # the H3's defaults until the host sets them (h3_definition's H3CommandHW)
        self.min_deg = np.array([-25.0, 0.0, -25.0, -25.0, 0.0, -25.0])
        self.max_deg = np.array([100.0, 100.0, 25.0, 100.0, 100.0, 25.0])
        self.exo_state = 0
        self.frames_seen: dict[str, int] = dict.fromkeys(_RECEIVED, 0)

    # -- receiving ---------------------------------------------------------------------
    def _receive(self, msg: can.Message, now: float) -> None:
        if msg.is_error_frame or msg.is_extended_id:
            return
        name = self.h3_route.get(msg.arbitration_id)
        if name is None:
            return
        if self.faults.drop_commands and self.rng.random() < self.faults.drop_commands:
            self.stats["dropped_received"] += 1
            return
        self.frames_seen[name] += 1
        # without choices and with scaling, every signal decodes to a number
        f = cast(dict[str, float], self.messages[name].decode(
            bytes(msg.data), decode_choices=False, scaling=True))
        self.last_host_heartbeat = now  # the H3 has no host heartbeat: any host frame is
        self.last_host_heartbeat_tick = self.tick_count  # the host being alive
        if name == "CommunicationMode":
            self.mode = int(f["Mode"])
            if self.mode not in (MODE_STOPPED, MODE_HIGH_RESOLUTION):
                log.warning("simulated H3: communication mode %d is not simulated (only "
                            "0 and 3): silent", self.mode)
            if self.fault_code is not None and not self.estop_pressed:
                self.fault_code = None  # this personality's re-arm
                self.exo_state = 0
        elif name == "ControlType":
            self.control_type = np.array([int(f[j]) for j in H3_JOINTS])
            self._apply_setpoints()
            driven = [self.control_type[JOINT_TO_H3[j]] == TORQUE_CONTROL for j in range(4)]
            if any(driven):
                self._enable()
            else:
                self._disable()
        elif name == "TorqueSetpoint":
            self.setpoint = np.array([float(f[j]) for j in H3_JOINTS])
            self._apply_setpoints()
        elif name == "MinAnglesAccepted":
            self.min_deg = np.array([float(f[j]) for j in H3_JOINTS])
        elif name == "MaxAnglesAccepted":
            self.max_deg = np.array([float(f[j]) for j in H3_JOINTS])
        elif name == "SimSync" and self.lockstep and self.enabled:
            self._tick()

    def _apply_setpoints(self) -> None:
        """Each driven joint's command: its torque setpoint in torque control, else zero
        (a zero command is the safe state's, applied whatever the device's state)."""
        for j in range(4):
            h = JOINT_TO_H3[j]
            torque = self.setpoint[h] if self.control_type[h] == TORQUE_CONTROL else 0.0
            self._command(j, {"torque": float(torque)})

    # -- one period ----------------------------------------------------------------------
    def _tick(self) -> None:
        if self.enabled and self.fault_code is None:
            deg = np.degrees(self.angle.reshape(4))
            for j in range(4):
                h = JOINT_TO_H3[j]
                if self.control_type[h] != MOTOR_DISABLED and not (
                        self.min_deg[h] <= deg[j] <= self.max_deg[h]):
                    self._latch(ANGLE_LIMIT, self.layout.joint_ids[j])
                    break
        super()._tick()

    def _send_fault(self, joint: int = 0) -> None:
        """The H3 has no fault frame: the state frame reports the failure."""
        if self.exo_state == 0:  # (a refused enable re-reports the latched one)
            if joint in self.layout.joint_ids and self.fault_code != EMERGENCY_STOP:
                self.exo_state = FAILURE_BASE + JOINT_TO_H3[self.layout.joint_ids.index(joint)]
            else:
                self.exo_state = ALL_JOINTS_BLOCKED
        if self.lockstep:
            self._send_states()  # lock-step: the host hears it without another step

    def _heartbeat(self) -> None:
        """The H3 sends no heartbeat (its stream is its sign of life)."""

    def _send_states(self) -> None:
        if self.mode != MODE_HIGH_RESOLUTION:
            return
        deg = np.degrees(self.angle)
        deg_s = np.degrees(self.velocity)
        nm = self.applied
        for prefix, (hip, knee) in _LEGS:
            for quantity, values in (("Angle", deg), ("Velocity", deg_s), ("Torque", nm),
                                     ("MotorTorque", nm)):
                flat = values.reshape(4)
                self._emit(f"{prefix}Leg{quantity}", {"Hip": float(flat[hip]),
                                                      "Knee": float(flat[knee]),
                                                      "Ankle": 0.0})
        self._emit("JointFootSwitch2", {"RightHeel": 0, "RightToe": 0, "LeftHeel": 0,
                                        "LeftToe": 0, "Battery": 24.0, "TriggerInput": 0})
        csec = self.tick_count * 100 // max(round(self.rate), 1)
        self._emit("ExoStateFrame2", {"State": self.exo_state, "CommandApp": 0,
                                      "TriggerCounter": 0,
                                      "RunTimeMin": (csec // 6000) % 256,
                                      "RunTimeSec": (csec // 100) % 60,
                                      "RunTimeCsec": csec % 100})

    def _emit(self, name: str, values: dict[str, float]) -> None:
        message = self.messages[name]
        lo = {s.name: s for s in message.signals}
        data = {}
        for k, v in values.items():  # saturate, as a firmware's 16-bit field would
            s = lo[k]
            bits = s.length
            raw_lo, raw_hi = ((-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if s.is_signed
                              else (0, 2 ** bits - 1))
            data[k] = min(max(v, raw_lo * s.scale), raw_hi * s.scale) if math.isfinite(
                v) else 0.0
        payload = message.encode(data, scaling=True, padding=True, strict=False)
        self._send(can.Message(arbitration_id=message.frame_id, data=payload,
                               is_extended_id=False))

    def snapshot(self) -> dict[str, Any]:
        """What the device holds now (for tests): mode, control types, limits, state."""
        return {"mode": self.mode, "control_type": self.control_type.tolist(),
                "min_deg": self.min_deg.tolist(), "max_deg": self.max_deg.tolist(),
                "exo_state": self.exo_state, "fault_code": self.fault_code,
                "enabled": self.enabled, "at": time.perf_counter()}
