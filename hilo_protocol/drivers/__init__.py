"""Device drivers, chosen by name from a registry (extendable by entry points).

A lab adds a driver by publishing an entry point in the group ``hilo_protocol.drivers``
(``name = "package.module:Class"``); a profile then selects it with ``driver: name``.
Drivers are imported lazily, and an import failure becomes one clear :class:`UserError`.
"""

from __future__ import annotations

import importlib

from hilo_protocol.drivers.base import DeviceContext, DeviceDriver
from hilo_protocol.errors import UserError
from hilo_protocol.plugins import plugin_entry_points

#: Built-in drivers: name → "module:Class".
BUILTIN_DRIVERS: dict[str, str] = {
    "sim": "hilo_protocol.drivers.sim:SimulatedExoskeleton",
    "can": "hilo_protocol.drivers.can:CanExoskeleton",
}

ENTRY_POINT_GROUP = "hilo_protocol.drivers"


def available_drivers() -> dict[str, str]:
    """Every driver name known, built-in and from entry points."""
    found = dict(BUILTIN_DRIVERS)
    for name, value in plugin_entry_points(ENTRY_POINT_GROUP):
        found.setdefault(name, value)
    return found


def driver_class(name: str) -> type[DeviceDriver]:
    """The driver class registered under ``name``."""
    drivers = available_drivers()
    if name not in drivers:
        raise UserError(f"device.driver: unknown driver {name!r} "
                        f"(available: {', '.join(sorted(drivers))})")
    module_name, _, class_name = drivers[name].partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as exc:
        raise UserError(f"device.driver: driver {name!r} could not be loaded: {exc}") from None
    return cls


def create_driver(name: str, context: DeviceContext) -> DeviceDriver:
    """Instantiate the driver ``name`` for ``context`` (through its ``create`` classmethod
    if it has one: a driver may pick how it runs, e.g. the CAN loop in its own process)."""
    cls = driver_class(name)
    factory = getattr(cls, "create", None)
    return factory(context) if callable(factory) else cls(context)


__all__ = ["DeviceContext", "DeviceDriver", "available_drivers", "create_driver"]
