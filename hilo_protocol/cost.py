"""The cost of a trial (paper, Eq. 1), as pure functions of recorded samples.

``J(K) = w1/J1 · Σ_{i=1}^{N-1} u_iᵀu_i / (N-1)``
``       + w2/J2 · Σ_{i=1}^{N} Δq_iᵀΔq_i / N + w3/J3 · Σ_j K_j``

Units, explicitly: torque ``u`` in Nm and ``J1`` in Nm; the tracking error ``Δq`` (after
the dead band) is recorded in radians and converted to **degrees** before squaring,
because ``J2`` is 2°; stiffness in Nm/rad and ``J3`` in Nm/rad. With
``normalisation="as_printed"`` the squared means are divided by the unsquared scales
exactly as Eq. 1 prints them; ``"squared"`` divides by ``J1²`` and ``J2²`` instead.
The effort sum runs over the first ``N-1`` kept samples, as printed.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt


class Normalisation(StrEnum):
    """How the squared effort and tracking means are scaled."""

    AS_PRINTED = "as_printed"
    SQUARED = "squared"


@dataclass(frozen=True)
class CostWeights:
    """Weights ``w`` and scales ``J`` of Eq. 1 (J in Nm, degrees, Nm/rad)."""

    w_effort: float = 3.0
    w_tracking: float = 1.0
    w_stiffness: float = 0.1
    j_effort_nm: float = 40.0
    j_tracking_deg: float = 2.0
    j_stiffness_nm_per_rad: float = 400.0
    normalisation: Normalisation = Normalisation.AS_PRINTED


@dataclass(frozen=True)
class TrialCost:
    """The weighted terms of Eq. 1 and their sum."""

    effort: float
    tracking: float
    stiffness: float

    @property
    def total(self) -> float:
        """``effort + tracking + stiffness``."""
        return self.effort + self.tracking + self.stiffness


def kept_samples(time_s: npt.ArrayLike, discard_s: float) -> np.ndarray:
    """Boolean mask of the samples after the first ``discard_s`` seconds of a trial."""
    return np.asarray(time_s, dtype=float) >= discard_s - 1e-9


def trial_cost(torque_nm: np.ndarray, tracking_error_rad: np.ndarray,
               stiffness_nm_per_rad: np.ndarray, weights: CostWeights) -> TrialCost:
    """Eq. 1 for the kept samples of one trial.

    ``torque_nm`` and ``tracking_error_rad`` are (N, joints) arrays of the joints the cost
    covers; ``stiffness_nm_per_rad`` lists every joint stiffness summed by the third term.
    """
    u = np.asarray(torque_nm, dtype=float)
    dq_deg = np.degrees(np.asarray(tracking_error_rad, dtype=float))
    u = u.reshape(u.shape[0], -1)
    dq_deg = dq_deg.reshape(dq_deg.shape[0], -1)
    n = dq_deg.shape[0]
    if n < 2 or u.shape[0] != n:
        raise ValueError(f"a trial cost needs at least 2 kept samples of each, got {n}")
    squared = weights.normalisation == Normalisation.SQUARED
    j1 = weights.j_effort_nm**2 if squared else weights.j_effort_nm
    j2 = weights.j_tracking_deg**2 if squared else weights.j_tracking_deg
    effort_mean = float(np.einsum("ij,ij->", u[:-1], u[:-1])) / (n - 1)
    tracking_mean = float(np.einsum("ij,ij->", dq_deg, dq_deg)) / n
    k_sum = float(np.sum(stiffness_nm_per_rad))
    return TrialCost(
        effort=weights.w_effort / j1 * effort_mean,
        tracking=weights.w_tracking / j2 * tracking_mean,
        stiffness=weights.w_stiffness / weights.j_stiffness_nm_per_rad * k_sum,
    )
