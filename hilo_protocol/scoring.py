"""Pure helpers for one trial: the stiffness a step applies and the cost of its samples."""

from __future__ import annotations

import numpy as np

from hilo_protocol.config.schema import Condition, CostLegs
from hilo_protocol.core_types import SampleBlock
from hilo_protocol.cost import CostWeights, TrialCost, kept_samples, trial_cost


def leg_stiffness(trained: tuple[float, float] | list[float], untrained: float,
                  trained_index: int) -> np.ndarray:
    """The (2 legs, 2 joints) stiffness: ``trained`` (hip, knee) on the trained leg."""
    k = np.full((2, 2), float(untrained))
    k[trained_index] = np.asarray(trained, dtype=float)
    return k


def condition_stiffness(condition: Condition, baseline: float, best: list[float] | None,
                        last_mean: list[float] | None) -> list[float] | None:
    """The trained leg's (hip, knee) stiffness of a validation condition (None: none)."""
    if condition == Condition.no_assistance:
        return None
    if condition == Condition.baseline:
        return [baseline, baseline]
    chosen = best if condition == Condition.best else last_mean
    if chosen is None:
        raise ValueError(f"condition {condition} needs an optimisation result first")
    return [float(x) for x in chosen]


def score_trial(samples: SampleBlock, stiffness: np.ndarray, discard_s: float,
                trained_index: int, legs: CostLegs, weights: CostWeights) -> TrialCost:
    """Eq. 1 over the samples after ``discard_s``, for the legs the cost covers.

    The stiffness term sums all four applied joint stiffnesses, as printed.
    """
    keep = kept_samples(samples.time_s, discard_s)
    leg_index = [trained_index] if legs == CostLegs.trained else [0, 1]
    torque = samples.torque[keep][:, leg_index, :].reshape(int(keep.sum()), -1)
    error = samples.tracking_error[keep][:, leg_index, :].reshape(int(keep.sum()), -1)
    return trial_cost(torque, error, np.asarray(stiffness).ravel(), weights)
