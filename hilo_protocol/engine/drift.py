"""Config drift: the parts of a config that change the optimisation, and their diff.

A session that resumes a participant compares these values with the ones journaled by
the participant's first session and refuses to continue on a difference unless the
operator accepts it (``accept_config_change=true``, journaled).
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from enum import Enum
from typing import Any

from hilo_protocol.config.schema import AppConfig
from hilo_protocol.reference_path import ReferencePath

#: Config sections whose values change what is optimised or how.
SECTIONS = ("controller", "cost", "optimizer", "protocol")
PARTICIPANT_KEYS = ("id", "trained_leg", "untrained_stiffness", "seed", "model")
DEVICE_KEYS = ("rate_hz", "limits")
#: Protocol keys that change how the operator is asked, not what is optimised, and the
#: guard that refuses a trial with too many samples lost (it decides whether a trial is
#: run again, not how it is scored; studies begun before it resume under it).
OPERATOR_KEYS = ("protocol.prompts", "protocol.review", "device.limits.max_lost_fraction")


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if dataclasses.is_dataclass(value):
        value = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        for key, item in value.items():
            _flatten(f"{prefix}.{key}", item, out)
    elif isinstance(value, (list, tuple)):
        out[prefix] = [str(v) if isinstance(v, Enum) else v for v in value]
    else:
        out[prefix] = str(value) if isinstance(value, Enum) else value


def optimisation_settings(app: AppConfig, path: ReferencePath,
                          outcome_options: Sequence[str] = ()) -> dict[str, Any]:
    """Flat ``key → value`` of everything that changes the optimisation.

    ``outcome_options`` are the keys of ``device.options`` that change a trial's outcome
    (the driver's :attr:`~hilo_protocol.drivers.base.DeviceDriver.outcome_options`); a
    key the profile does not set is absent.
    """
    out: dict[str, Any] = {}
    for section in SECTIONS:
        _flatten(section, getattr(app, section), out)
    for key in PARTICIPANT_KEYS:
        _flatten(f"participant.{key}", getattr(app.participant, key), out)
    for key in DEVICE_KEYS:
        _flatten(f"device.{key}", getattr(app.device, key), out)
    for key in outcome_options:
        if key in app.device.options:
            out[f"device.options.{key}"] = app.device.options[key]
    for key in OPERATOR_KEYS:
        out.pop(key, None)
    out["path.points_sha256"] = hashlib.sha256(path.points.tobytes()).hexdigest()[:16]
    return out


#: Settings added in later versions, with the value that behaves as before they existed:
#: a study begun before them resumes without a "configuration change" when they have it.
ADDED_SETTINGS: dict[str, Any] = {
    "optimizer.reevaluations": 1, "optimizer.startup_trials": 7, "optimizer.surrogate_after": 3,
    # studies begun before participant.model simulated the guidance model
    "participant.model": "guidance",
    # studies begun before the simulator measured and applied in the bus's steps: exact
    "device.options.angle_resolution_rad": 0.0, "device.options.torque_resolution_nm": 0.0,
}


def diff_settings(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Readable lines ``key: old → new`` for every changed, added or removed key."""
    lines = []
    for key in sorted(set(old) | set(new)):
        if key not in old and key in ADDED_SETTINGS and new.get(key) == ADDED_SETTINGS[key]:
            continue
        if old.get(key, "<absent>") != new.get(key, "<absent>"):
            lines.append(f"{key}: {old.get(key, '<absent>')} → {new.get(key, '<absent>')}")
    return lines
