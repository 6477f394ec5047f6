"""A tidy CSV per recorded trial: one row per sample, one named column per variable, the
unit in the name (``angle_left_hip_rad``, ``torque_left_hip_nm``). Empty cells are
missing values (the gait phase where it is unknown)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hilo_protocol.export.tables import number_lines
from hilo_protocol.recording.reader import TrialSamples
from hilo_protocol.recording.schemas import QUANTITIES, joint_columns

#: The unit suffix of each per-joint quantity in a column name.
UNITS: dict[str, str] = {"angle": "rad", "reference": "rad", "tracking_error": "rad",
                         "torque": "nm", "stiffness": "nm_per_rad", "damping": "nms_per_rad"}

#: The columns that name the trial (the same on every row, so files concatenate).
KEYS: tuple[str, ...] = ("participant", "step", "attempt")


def columns() -> list[str]:
    """Every column of a trial's CSV, in order."""
    per_joint = [f"{c}_{UNITS[q]}" for q in (*QUANTITIES, "stiffness", "damping")
                 for c in joint_columns(q)]
    return [*KEYS, "time_s", "log_time_ns", "phase", *per_joint]


def write_trial(trial: TrialSamples, participant: str, path: Path) -> Path:
    """The CSV of ``trial`` at ``path``."""
    n = len(trial)
    values: list[np.ndarray] = [trial.time_s, trial.log_time_ns, trial.phase]
    for quantity in QUANTITIES:
        values.extend(getattr(trial, quantity).reshape(n, 4).T)
    for gains in (trial.stiffness, trial.damping):
        flat = np.full(4, np.nan) if gains is None else np.asarray(gains, float).reshape(4)
        values.extend(np.full(n, v) for v in flat)
    prefix = f"{participant},{trial.step},{trial.attempt},"
    rows = number_lines(values, ",", "")
    path.write_text(",".join(columns()) + "\n" + "".join(prefix + r + "\n" for r in rows),
                    encoding="utf-8")
    return path
