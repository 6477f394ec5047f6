"""Which device the simulated firmware plays (``simulated_firmware.personality``)."""

from __future__ import annotations

from typing import Any

from hilo_protocol.drivers.can.firmware import SimulatedFirmware
from hilo_protocol.errors import UserError

#: Messages the H3 personality speaks, by their published names (technaid_h3.dbc).
H3_MESSAGES = ("CommunicationMode", "ControlType", "TorqueSetpoint", "MinAnglesAccepted",
               "MaxAnglesAccepted", "SimSync", "RightLegAngle", "LeftLegAngle",
               "RightLegVelocity", "LeftLegVelocity", "RightLegTorque", "LeftLegTorque",
               "RightLegMotorTorque", "LeftLegMotorTorque", "JointFootSwitch2",
               "ExoStateFrame2")


def firmware_class(personality: str) -> type[SimulatedFirmware]:
    """The simulated firmware of ``personality``: ``generic`` (the generic layout,
    docs/can.md §2) or ``technaid_h3`` (the Technaid Exo-H3's protocol, §11). Both drive
    the same virtual participant (:class:`SimulatedFirmware`'s model)."""
    if personality == "technaid_h3":
        from hilo_protocol.drivers.can.h3_firmware import TechnaidH3Firmware
        return TechnaidH3Firmware
    return SimulatedFirmware


def check_personality(personality: str, layout: Any) -> None:
    """One line if the profile's database cannot carry ``personality``'s frames."""
    if personality != "technaid_h3":
        return
    names = {m.name for m in layout.db.messages}
    missing = [n for n in H3_MESSAGES if n not in names]
    if missing:
        raise UserError(f"device.options.simulated_firmware.personality: technaid_h3 speaks "
                        f"the H3's frames, but {layout.path.name} has no "
                        f"{', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''} "
                        "(use database: technaid_h3.dbc)")
