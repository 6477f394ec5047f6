"""Compute every table of the analysis from a loaded study (no files written)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import pandas as pd

from hilo_protocol.analysis import noise as noise_mod
from hilo_protocol.analysis import stats
from hilo_protocol.analysis.loading import Study
from hilo_protocol.analysis.stats import AnovaEffect, Design, Normality

T = TypeVar("T")


@dataclass
class Analysis:
    """The study and every result the report and figures show."""

    study: Study
    units: pd.DataFrame  # participant × day × condition: cost (mean), sd, n
    design: Design
    two_way: list[AnovaEffect] = field(default_factory=list)
    one_way: list[AnovaEffect] = field(default_factory=list)
    normality: list[Normality] = field(default_factory=list)
    posthoc: pd.DataFrame = field(default_factory=pd.DataFrame)
    noise: pd.DataFrame = field(default_factory=pd.DataFrame)
    power: pd.DataFrame = field(default_factory=pd.DataFrame)
    problems: list[str] = field(default_factory=list)  # tests that could not be computed

    def figure_units(self) -> pd.DataFrame:
        """The units the validation figures show: the analysed participants and days
        when the ANOVAs ran (so figures and statistics agree), else all of them."""
        if not self.design.runnable:
            return self.units
        u = self.units
        return u[u["participant"].isin(self.design.participants) & u["day"].isin(
            self.design.days)].reset_index(drop=True)


def _attempt(problems: list[str], what: str, fn: Callable[..., T], *args: Any) -> T | None:
    """Run one test; a failure (degenerate data) becomes a line in the report."""
    try:
        return fn(*args)
    except Exception as exc:  # the library's own message is the most precise reason
        problems.append(f"{what}: not computable ({type(exc).__name__}: {exc})")
        return None


def analyse(study: Study) -> Analysis:
    """Validation units, the ANOVAs, their assumption checks, post-hoc tests and noise."""
    units = stats.validation_units(study.validation())
    design = stats.design(units) if not units.empty else Design(
        [], [], None, None, ["no validation trial recorded yet: the ANOVAs were not run"])
    result = Analysis(study=study, units=units, design=design)
    problems = result.problems
    if design.two_way is not None:
        result.two_way = _attempt(problems, "two-way ANOVA", stats.two_way_anova,
                                  design.two_way) or []
        normal = _attempt(problems, "Shapiro–Wilk (two-way)", stats.residual_normality,
                          "two-way", design.two_way, ["controller", "day"])
        if normal is not None:
            result.normality.append(normal)
    if design.one_way is not None:
        result.one_way = _attempt(problems, "one-way ANOVA", stats.one_way_anova,
                                  design.one_way) or []
        normal = _attempt(problems, "Shapiro–Wilk (one-way)", stats.residual_normality,
                          "one-way", design.one_way, ["controller"])
        if normal is not None:
            result.normality.append(normal)
        posthoc = _attempt(problems, "post-hoc tests", stats.posthoc, design)
        result.posthoc = posthoc if posthoc is not None else pd.DataFrame()
    if not units.empty:
        result.noise = noise_mod.noise(units)
        analysed = result.noise[result.noise["participant"].isin(design.participants)]
        if design.one_way is not None and len(design.days) == 1:
            analysed = analysed[analysed["day"] == str(design.days[0])]
        power = _attempt(problems, "power", noise_mod.power, design.one_way, analysed)
        result.power = power if power is not None else pd.DataFrame()
    return result


def optimisation_summary(study: Study) -> pd.DataFrame:
    """Per participant: generations, best trial, last mean and final step size."""
    rows = []
    for p in study.participants:
        best = p.best_trial()
        told = p.told
        means, covs = p.mean_path()
        row = {
            "participant": p.id,
            "days_completed": " ".join(map(str, p.days_completed)) or "none",
            "generations": len(told),
            "best_step": None if best is None else best["step"],
            "best_k_hip": np.nan if best is None else float(best["k_hip"]),
            "best_k_knee": np.nan if best is None else float(best["k_knee"]),
            "best_cost": np.nan if best is None else float(best["cost"]),
            "last_mean_k_hip": float(means[-1][0]), "last_mean_k_knee": float(means[-1][1]),
            "final_sigma": told[-1].sigma_after if told else np.nan,
            "final_sd_hip": float(np.sqrt(covs[-1][0, 0])),
            "final_sd_knee": float(np.sqrt(covs[-1][1, 1])),
        }
        val = p.trials[(p.trials["phase"] == "validation") & (p.trials["condition"] == "best")]
        last_day = val[val["day"] == val["day"].max()] if len(val) else val
        row["best_validated_cost"] = float(last_day["cost"].mean()) if len(val) else np.nan
        for day, event in sorted(p.day_results.items()):
            mean = event.get("last_mean") or [np.nan, np.nan]
            row[f"day{day}_last_mean_k_hip"], row[f"day{day}_last_mean_k_knee"] = mean
        rows.append(row)
    return pd.DataFrame(rows)


def generations_table(study: Study) -> pd.DataFrame:
    """Every distribution G1 … G(n+1) of every participant: mean, σ²C, costs."""
    rows = []
    for p in study.participants:
        means, covs = p.mean_path()
        for k, (m, c) in enumerate(zip(means, covs, strict=True)):
            g = p.generations[k] if k < len(p.generations) else None
            costs = g.costs if g is not None else np.array([])
            scored = bool(costs.size) and g is not None and g.told
            rows.append({
                "participant": p.id, "distribution": f"G{k + 1}",
                "generation_sampled": g.number if g is not None else None,
                "day": g.day if g is not None else None,
                "mean_k_hip": m[0], "mean_k_knee": m[1],
                "cov_hip_hip": c[0, 0], "cov_hip_knee": c[0, 1], "cov_knee_knee": c[1, 1],
                "sigma_after": g.sigma_after if g is not None else None,
                "cost_min": float(np.nanmin(costs)) if scored else np.nan,
                "cost_median": float(np.nanmedian(costs)) if scored else np.nan,
            })
    return pd.DataFrame(rows)
