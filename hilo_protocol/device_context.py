"""What a device driver is told about its session: the limits and the session's context.

:class:`DeviceLimits` are the device profile's limits no command may exceed;
:class:`DeviceContext` is everything a driver (simulated or real) needs to serve a
session. Both live below the drivers and the simulator, which both use them;
:mod:`hilo_protocol.drivers.base` re-exports them for drivers written against it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from hilo_protocol.clock import Clock
from hilo_protocol.controller import ControllerSettings
from hilo_protocol.core_types import LEGS
from hilo_protocol.errors import UserError
from hilo_protocol.reference_path import ReferencePath


@dataclass(frozen=True)
class DeviceLimits:
    """Limits no command may exceed, and the envelope's timings (from the device profile).

    Angles in radians ``(min, max)``, velocity in rad/s, times in seconds.
    """

    max_stiffness: float  # Nm/rad
    max_torque: float  # Nm
    hip_angle: tuple[float, float] = (math.radians(-60.0), math.radians(140.0))
    knee_angle: tuple[float, float] = (math.radians(-30.0), math.radians(140.0))
    max_velocity: float = math.radians(1500.0)
    state_timeout_s: float = 0.1  # no joint state for this long → safe state
    loop_timeout_s: float = 0.1  # host loop silent for this long → safe state
    ramp_s: float = 1.0  # torque ramps up over this long at each trial's start
    #: More of a trial's samples lost than this fraction: the trial is not completed.
    max_lost_fraction: float = 0.05

    @classmethod
    def from_config(cls, cfg: Any) -> DeviceLimits:
        """Check a ``device.limits`` config section and convert it (degrees → radians).

        Raises :class:`UserError` naming ``device.limits.<key>`` for a bad value.
        """
        def need(ok: bool, key: str, what: str) -> None:
            if not ok:
                raise UserError(f"device.limits.{key}: must be {what}, got {getattr(cfg, key)!r}")

        def finite(*values: float) -> bool:
            return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)

        def angle_range(key: str) -> tuple[float, float]:
            pair = list(getattr(cfg, key))
            need(len(pair) == 2 and finite(*pair) and pair[0] < pair[1], key,
                 "[min, max] in degrees with min < max")
            return math.radians(pair[0]), math.radians(pair[1])

        for key in ("max_stiffness", "max_torque_nm", "max_velocity_deg_s"):
            need(finite(getattr(cfg, key)) and getattr(cfg, key) > 0, key, "a number > 0")
        for key in ("state_timeout_s", "loop_timeout_s"):
            need(finite(getattr(cfg, key)) and 0.001 <= getattr(cfg, key) <= 10, key,
                 "between 0.001 and 10 s")
        need(finite(cfg.ramp_s) and 0 <= cfg.ramp_s <= 60, "ramp_s", "between 0 and 60 s")
        need(finite(cfg.max_lost_fraction) and 0 <= cfg.max_lost_fraction < 1,
             "max_lost_fraction", "at least 0 and less than 1")
        return cls(max_stiffness=float(cfg.max_stiffness), max_torque=float(cfg.max_torque_nm),
                   hip_angle=angle_range("hip_angle_deg"),
                   knee_angle=angle_range("knee_angle_deg"),
                   max_velocity=math.radians(cfg.max_velocity_deg_s),
                   state_timeout_s=float(cfg.state_timeout_s),
                   loop_timeout_s=float(cfg.loop_timeout_s), ramp_s=float(cfg.ramp_s),
                   max_lost_fraction=float(cfg.max_lost_fraction))


@dataclass(frozen=True)
class DeviceContext:
    """Everything a driver needs to know about the session it serves."""

    participant_id: str
    participant_seed: int
    trained_leg: str  # "left" or "right"
    reference_path: ReferencePath
    controller: ControllerSettings
    limits: DeviceLimits
    rate_hz: float
    clock: Clock
    realtime: bool = False
    options: dict[str, Any] = field(default_factory=dict)
    #: The simulator's human model (``participant.model``; real devices ignore it).
    participant_model: str = "tracking"

    @property
    def trained_index(self) -> int:
        """Index of the trained leg in :data:`LEGS`."""
        return LEGS.index(self.trained_leg)
