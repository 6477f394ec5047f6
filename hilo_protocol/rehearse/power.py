"""Statistical power of the validation design, from a rehearsed population.

The question a lab asks before recruiting: *if the optimised controller really is better,
how often will our validation trials show it?* The paper's design: ``N`` participants
(6), each walking every condition in ``R`` rounds a day (3) on each of ``D`` days (2);
the optimised controller (``last_mean``) is compared with the baseline. We take the
paper's post-hoc comparison as the test: a paired t-test over participants of the mean
per-participant difference ``cost(last_mean) − cost(baseline)``, two-sided, at
``α = 0.05 / 3`` (Bonferroni over the three pairs of baseline, best and last mean), and
call it a detection when it rejects with the optimised controller cheaper.

Two estimates, both from the validation trials of the rehearsed population:

- **Empirical** (:func:`empirical_power`): draw ``N`` participants with replacement
  from the population, many times, and count detections — the design's power, with
  nothing assumed.
- **Model** (:func:`model_power`): per-participant mean difference ``δ_i`` ~
  N(δ, τ²) and round-to-round scatter ``σ_w²`` around it, estimated from the same
  trials; a participant's mean over ``R·D`` trials then has variance ``τ² + σ_w²/(R·D)``
  and the power of the t-test follows from the noncentral t distribution. This is what
  tells how many rounds or participants reach 80 % (:func:`rounds_needed`,
  :func:`participants_needed`). Between-participant scatter ``τ`` is not averaged away
  by more rounds, so rounds alone may never reach 80 %.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

__all__ = ["Differences", "empirical_power", "model_power", "participants_needed",
           "rounds_needed", "validation_differences"]

#: The comparison's level: 0.05 with Bonferroni over the paper's three pairs.
ALPHA = 0.05 / 3
#: Power a design should reach.
TARGET = 0.8


@dataclass(frozen=True)
class Differences:
    """Per participant, the validation differences ``cost(treatment) − cost(control)``."""

    values: list[np.ndarray]  # one array per participant: one value per (day, round)

    @property
    def means(self) -> np.ndarray:
        """Each participant's mean difference."""
        return np.array([float(np.mean(v)) for v in self.values])

    def components(self) -> tuple[float, float, float]:
        """``(δ, τ, σ_w)``: mean difference, between- and within-participant sd."""
        means = self.means
        counts = np.array([len(v) for v in self.values])
        within = [np.var(v, ddof=1) * (len(v) - 1) for v in self.values if len(v) > 1]
        dof = int(np.sum(counts[counts > 1] - 1))
        sw2 = float(np.sum(within) / dof) if dof else 0.0
        tau2 = max(float(np.var(means, ddof=1)) - sw2 * float(np.mean(1.0 / counts)), 0.0) \
            if len(means) > 1 else 0.0
        return float(np.mean(means)), math.sqrt(tau2), math.sqrt(sw2)


def validation_differences(validation: list[list[dict]], treatment: str = "last_mean",
                           control: str = "baseline") -> Differences:
    """Paired differences per (day, round) from each participant's validation trials."""
    values = []
    for trials in validation:
        cells: dict[tuple[int, int], dict[str, float]] = {}
        for t in trials:
            cells.setdefault((t["day"], t["round"]), {})[t["condition"]] = t["cost"]
        d = [c[treatment] - c[control] for c in cells.values()
             if treatment in c and control in c]
        if d:
            values.append(np.array(d, dtype=float))
    return Differences(values)


def _detects(means: np.ndarray, alpha: float) -> bool:
    if len(means) < 2 or np.all(means == means[0]):
        return bool(len(means) >= 2 and means[0] < 0)
    t, p = stats.ttest_1samp(means, 0.0)
    return bool(p < alpha and t < 0)


def empirical_power(diffs: Differences, participants: int, draws: int = 2000,
                    seed: int = 0, alpha: float = ALPHA) -> float:
    """Share of ``draws`` resampled groups of ``participants`` in which the test detects."""
    means = diffs.means
    rng = np.random.default_rng(seed)
    hits = sum(_detects(means[rng.integers(0, len(means), participants)], alpha)
               for _ in range(draws))
    return hits / draws


def model_power(delta: float, tau: float, sigma_w: float, participants: int,
                trials_per_participant: int, alpha: float = ALPHA) -> float:
    """Power of the two-sided paired t-test for a benefit ``−delta`` (model, module docs)."""
    n = int(participants)
    if n < 2:
        return 0.0
    var = tau ** 2 + sigma_w ** 2 / max(int(trials_per_participant), 1)
    if var <= 0:
        return 1.0 if delta < 0 else 0.0
    ncp = -delta / math.sqrt(var / n)  # positive when the treatment is cheaper
    crit = stats.t.ppf(1 - alpha / 2, n - 1)
    return float(stats.nct.sf(crit, n - 1, ncp))


def rounds_needed(delta: float, tau: float, sigma_w: float, participants: int, days: int,
                  limit: int = 50, target: float = TARGET) -> int | None:
    """Fewest validation rounds a day reaching ``target`` power (None: not within ``limit``)."""
    for rounds in range(1, limit + 1):
        if model_power(delta, tau, sigma_w, participants, rounds * days) >= target:
            return rounds
    return None


def participants_needed(delta: float, tau: float, sigma_w: float, trials: int,
                        limit: int = 1000, target: float = TARGET) -> int | None:
    """Fewest participants reaching ``target`` power (None: not within ``limit``)."""
    for n in range(2, limit + 1):
        if model_power(delta, tau, sigma_w, n, trials) >= target:
            return n
    return None
