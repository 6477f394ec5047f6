"""A second node on a CAN driver's channel, decoding the host's commands for the suite.

:class:`CanWire` is the :class:`~hilo_protocol.testing.driver.CommandMonitor` of the
driver conformance suite for a device profile with the generic layout (``exo_h3`` as
shipped, or a copy with other ids, names or a DBC of the lab's own; not a packed layout
such as ``technaid_h3``). It reads the profile's options — the joints' ids, the
``torque_command``, ``control`` and ``sync`` roles and their signals — and decodes every
frame with cantools from the profile's DBC, independently of the driver's own layout
code, so a wrong id or signal in either shows up::

    def command_monitor(self, driver):
        return CanWire(driver.context.options)

On hardware it needs an interface where a second handle sees the host's own frames
(socketcan does; see docs/can.md §8).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

from hilo_protocol.testing.driver import WireCommand

__all__ = ["CanWire"]

#: The suite's joints in order: left hip, left knee, right hip, right knee.
JOINTS = ("left_hip", "left_knee", "right_hip", "right_knee")


def _database_path(name: str) -> Path:
    from hilo_protocol.resources import devices_dir

    path = Path(name)
    return path if path.is_absolute() or path.exists() else devices_dir() / name


class CanWire:
    """What reaches the device on a CAN channel, as the suite's :class:`WireCommand`s."""

    def __init__(self, options: dict[str, Any]) -> None:
        """Listen on the channel of a CAN profile's ``options`` (a context's options)."""
        import can
        import cantools
        from cantools.database.can import Database

        # a message database: load_file returns a diagnostics one only for a .cdd file
        dbc = cast(Database, cantools.database.load_file(
            str(_database_path(options["database"]))))
        messages, signals = options["messages"], options["signals"]
        #: frame id → (kind, joint, DBC message, {field: signal})
        self._routes: dict[int, tuple[str, int | None, Any, dict[str, str]]] = {}
        torque = messages["torque_command"]
        for joint, name in enumerate(JOINTS):
            ids = options["joints"][name]
            frame_id = ids["command_id"] if isinstance(ids, dict) else torque["id"] + ids
            self._routes[frame_id] = ("torque", joint, dbc.get_message_by_name(torque["name"]),
                                      signals["torque_command"])
        for role, kind in (("control", "enable"), ("sync", "step")):
            if messages.get(role):
                self._routes[messages[role]["id"]] = (
                    kind, None, dbc.get_message_by_name(messages[role]["name"]),
                    signals.get(role) or {})
        self.bus = can.Bus(interface=options["interface"], channel=options["channel"])
        self._seen: list[WireCommand] = []

    def commands(self) -> list[WireCommand]:
        """Every command seen since the monitor opened, in order."""
        while (msg := self.bus.recv(0.0)) is not None:
            route = None if msg.is_error_frame else self._routes.get(msg.arbitration_id)
            if route is None:
                continue
            kind, joint, message, fields = route
            values = message.decode(bytes(msg.data), decode_choices=False, scaling=True)
            if kind == "torque":
                self._seen.append(WireCommand(
                    "torque", joint, float(values[fields["torque"]]),
                    bool(values[fields["enable"]]) if fields.get("enable") else False))
            elif kind == "enable":
                self._seen.append(WireCommand("enable", enable=bool(values[fields["enable"]])))
            else:
                self._seen.append(WireCommand("step"))
        return list(self._seen)

    def close(self) -> None:
        """Leave the channel."""
        self.bus.shutdown()
