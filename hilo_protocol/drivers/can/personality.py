"""Which device the simulated firmware plays (``simulated_firmware.personality``)."""

from __future__ import annotations

from hilo_protocol.drivers.can.firmware import SimulatedFirmware


def firmware_class(personality: str) -> type[SimulatedFirmware]:
    """The simulated firmware of ``personality``: ``generic`` (the generic layout,
    docs/can.md §2) or ``technaid_h3`` (the Technaid Exo-H3's protocol, §11). Both drive
    the same virtual participant (:class:`SimulatedFirmware`'s model)."""
    if personality == "technaid_h3":
        from hilo_protocol.drivers.can.h3_firmware import TechnaidH3Firmware
        return TechnaidH3Firmware
    return SimulatedFirmware
