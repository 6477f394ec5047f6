"""OpenSim storage files of every recorded trial: the joint angles as a ``.mot`` (degrees)
and the exoskeleton's torques as a ``.sto`` (Nm), a pair per attempt.

The format (OpenSim's ``Storage``): a name line, ``version=1``, ``nRows=N``,
``nColumns=M`` (counting ``time``), ``inDegrees=yes|no``, ``endheader``, then a
tab-separated table with a header line, ``time`` first. Coordinates are named as in
OpenSim's gait models (``hip_flexion_l``, ``knee_angle_l``, …), flexion positive for both
joints, as recorded (Rajagopal 2015's convention; gait2392's knee is flexion-negative).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hilo_protocol.core_types import JOINTS, LEGS
from hilo_protocol.export.tables import number_lines
from hilo_protocol.recording.reader import TrialSamples

#: OpenSim coordinate of each joint (our names → the gait models' names).
COORDINATES: dict[str, str] = {"hip": "hip_flexion", "knee": "knee_angle"}


def coordinate_names() -> list[str]:
    """The four coordinates, legs × joints in anatomical order: ``hip_flexion_l``, …"""
    return [f"{COORDINATES[joint]}_{leg[0]}" for leg in LEGS for joint in JOINTS]


def storage_text(name: str, labels: Sequence[str], columns: Sequence[np.ndarray],
                 in_degrees: bool) -> str:
    """An OpenSim storage file: header, ``endheader``, ``labels`` and the rows."""
    rows = number_lines(columns, "\t", "NaN")
    header = [name, "version=1", f"nRows={len(rows)}", f"nColumns={len(labels)}",
              f"inDegrees={'yes' if in_degrees else 'no'}", "endheader", "\t".join(labels)]
    return "\n".join(header + rows) + "\n"


def write_trial(trial: TrialSamples, participant: str, stem: str, folder: Path) -> list[Path]:
    """``<stem>.mot`` (angles, degrees) and ``<stem>_torques.sto`` (Nm) in ``folder``."""
    n = len(trial)
    title = f"{participant} {trial.step} attempt {trial.attempt} ({trial.status})"
    angles = np.degrees(trial.angle.reshape(n, 4))
    torques = trial.torque.reshape(n, 4)
    names = coordinate_names()
    mot = folder / f"{stem}.mot"
    sto = folder / f"{stem}_torques.sto"
    mot.write_text(storage_text(f"{title}: joint angles", ["time", *names],
                                [trial.time_s, *angles.T], in_degrees=True), encoding="utf-8")
    sto.write_text(storage_text(f"{title}: exoskeleton torques",
                                ["time", *(f"{c}_moment" for c in names)],
                                [trial.time_s, *torques.T], in_degrees=False),
                   encoding="utf-8")
    return [mot, sto]
