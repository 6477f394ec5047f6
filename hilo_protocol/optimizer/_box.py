"""Small helpers shared by the optimisers: argument checks and the box handling of CMA-ES.

Box handling (see :mod:`hilo_protocol.optimizer.cmaes`): a sample is applied clipped into
[lower, upper], and for ranking it is told its cost plus a penalty on its distance to the
box::

    ranking value = cost + (max(costs) − min(costs)) · mean_i((x_i − clip(x_i)) / s_i)²

with ``s_i`` the distribution's standard deviation in coordinate i. Nothing here imports
pycma or Optuna.
"""

from __future__ import annotations

import math
import numbers
import operator
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["check_costs", "check_seed", "clip", "penalise", "penalty_scale", "ranking_values",
           "violation"]

_MAX = float(np.finfo(float).max)


def check_seed(seed: Any) -> int:
    """``seed`` as an int ≥ 0; ValueError naming the optimizer seed otherwise."""
    if isinstance(seed, bool):
        raise ValueError(f"optimizer seed must be an integer ≥ 0, got {seed!r}")
    try:
        value = operator.index(seed)
    except TypeError:
        raise ValueError(f"optimizer seed must be an integer ≥ 0, got {seed!r}") from None
    if value < 0:
        raise ValueError(f"optimizer seed must be an integer ≥ 0, got {value}")
    return value


def check_costs(costs: Sequence[float] | np.ndarray, expected: int) -> np.ndarray:
    """``costs`` as a float array of length ``expected``, all finite; ValueError otherwise."""
    try:
        values = list(costs)
    except TypeError:
        raise ValueError(f"costs must be a sequence of {expected} numbers") from None
    if len(values) != expected:
        raise ValueError(f"expected {expected} costs (one per candidate), got {len(values)}")
    for i, c in enumerate(values):
        if isinstance(c, bool) or not isinstance(c, numbers.Real) or not math.isfinite(c):
            raise ValueError(f"cost of candidate {i} must be a finite number, got {c!r}")
    return np.array(values, dtype=float)


def clip(x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """``x`` clipped coordinate-wise into [lower, upper] (rows of a 2-D array each)."""
    return np.minimum(np.maximum(x, lower), upper)


def violation(xs: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              std: np.ndarray) -> np.ndarray:
    """Per row of ``xs``: ``mean_i((x_i − clip(x_i)) / std_i)²`` (0 for feasible rows)."""
    excess = xs - clip(xs, lower, upper)
    return np.mean((excess / std) ** 2, axis=1)


def penalty_scale(costs: np.ndarray) -> float:
    """The penalty's factor: the spread of ``costs`` (1 if they are all equal)."""
    spread = float(np.max(costs) - np.min(costs))
    if not math.isfinite(spread):
        spread = _MAX
    return spread if spread > 0 else 1.0


def penalise(costs: np.ndarray, violations: np.ndarray, scale: float) -> np.ndarray:
    """``costs + scale · violations``, capped at the largest finite float."""
    return np.minimum(costs + scale * violations, _MAX)


def ranking_values(costs: np.ndarray, xs: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                   std: Callable[[], np.ndarray], scale: float | None = None) -> np.ndarray:
    """Costs plus the distance-to-box penalty of infeasible samples ``xs`` (rows).

    ``costs`` is returned unchanged (the same object) when every sample is feasible;
    ``std()`` (the distribution's per-coordinate standard deviation) is only called
    when some sample is not. ``scale`` defaults to :func:`penalty_scale` of ``costs``.
    """
    excess = xs - clip(xs, lower, upper)
    if not np.any(excess):
        return costs
    return penalise(costs, violation(xs, lower, upper, std()),
                    penalty_scale(costs) if scale is None else scale)
