"""The data every layer shares: legs and joints, a trial's command, its samples, its result.

The bottom of the package (it imports only numpy and the standard library), so the
simulator, the drivers, the recorder, the console, the feedback page and the analysis
all speak of samples without importing one another. Arrays use anatomical order: legs
``(left, right)`` × joints ``(hip, knee)``; :mod:`hilo_protocol.drivers.base` re-exports
every name here for drivers written against it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: The legs, in the order of every array's leg axis.
LEGS: tuple[str, str] = ("left", "right")
#: The joints, in the order of every array's joint axis.
JOINTS: tuple[str, str] = ("hip", "knee")


@dataclass(frozen=True)
class TrialCommand:
    """One trial for the device: how long, which stiffness, whether to assist at all."""

    step_id: str
    duration_s: float
    stiffness: np.ndarray  # (2 legs, 2 joints) Nm/rad
    assisted: bool
    seed: int  # randomness of a simulated device for this step


@dataclass
class SampleBlock:
    """Consecutive joint samples of a trial, all arrays with the same first axis ``N``."""

    time_s: np.ndarray  # (N,) seconds since the trial started
    angle: np.ndarray  # (N, 2, 2) actual joint angles [rad]
    reference: np.ndarray  # (N, 2, 2) closest point on the reference path [rad]
    tracking_error: np.ndarray  # (N, 2, 2) q_ref − q_act after the dead band [rad]
    torque: np.ndarray  # (N, 2, 2) assistance torque applied [Nm]
    phase: np.ndarray  # (N,) gait phase of the trained leg in [0, 1), NaN if unknown

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @staticmethod
    def concatenate(blocks: list[SampleBlock]) -> SampleBlock:
        """Join blocks in time order into one block."""
        names = ("time_s", "angle", "reference", "tracking_error", "torque", "phase")
        if not blocks:
            shapes = {"time_s": (0,), "phase": (0,)}
            return SampleBlock(**{n: np.zeros(shapes.get(n, (0, 2, 2))) for n in names})
        return SampleBlock(**{n: np.concatenate([getattr(b, n) for b in blocks]) for n in names})


@dataclass
class TrialResult:
    """What a device returns for a trial: its samples and the gains actually applied."""

    samples: SampleBlock
    stiffness: np.ndarray  # (2, 2) Nm/rad applied
    damping: np.ndarray  # (2, 2) Nm·s/rad applied
    completed: bool = True
    fault: str | None = None
    #: JSON-serialisable counters journaled with the trial (clamps, missed deadlines, ...).
    diagnostics: dict[str, Any] = field(default_factory=dict)


#: What receives a driver's sample blocks as a trial runs.
BlockCallback = Callable[[SampleBlock], None]
