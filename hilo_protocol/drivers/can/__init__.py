"""The CAN device driver: python-can transport, a DBC message layout, a simulated firmware.

* :mod:`~hilo_protocol.drivers.can.options` — the profile's ``device.options``.
* :mod:`~hilo_protocol.drivers.can.layout` — the message database bound to the profile.
* :mod:`~hilo_protocol.drivers.can.control` — the host's path controller, per sample.
* :mod:`~hilo_protocol.drivers.can.loop` — the host control loop (the bus thread).
* :mod:`~hilo_protocol.drivers.can.driver` — :class:`CanExoskeleton`, ``driver: can``.
* :mod:`~hilo_protocol.drivers.can.isolated` — :class:`IsolatedCan`, the engine's side of
  the host loop in a process of its own (real time); its processes in
  :mod:`~hilo_protocol.drivers.can.process`, their real-time settings in
  :mod:`~hilo_protocol.drivers.can.realtime`, the samples' bounded path in
  :mod:`~hilo_protocol.drivers.can.ring`, the bus between them in
  :mod:`~hilo_protocol.drivers.can.socket_bus`.
* :mod:`~hilo_protocol.drivers.can.firmware` — the simulated device node, with the
  simulator's virtual participant (:class:`hilo_protocol.sim.TrialSimulation`, open loop)
  inside it.
"""

from hilo_protocol.drivers.can.driver import CanExoskeleton
from hilo_protocol.drivers.can.firmware import SimulatedFirmware
from hilo_protocol.drivers.can.options import CanOptions, FirmwareFaults, parse_options

__all__ = ["CanExoskeleton", "CanOptions", "FirmwareFaults", "SimulatedFirmware",
           "parse_options"]
