"""docs/analysis.md's generated blocks: the six-participant study's numbers and figures.

Each producer takes the :class:`docs_runs.Runs` of a regeneration and returns the
Markdown of one block (or, for the figures, the files). Numbers are formatted to the
precision the page shows; the text around them is fixed here, so a block reads the same
for any outcome and says which way the outcome went.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import pandas as pd
    from docs_runs import Runs

#: The controllers the ANOVAs compare, and α (as hilo_protocol.analysis.stats).
CONTROLLERS = ("baseline", "best", "last_mean")
PAIRS = (("best", "baseline"), ("last_mean", "baseline"), ("best", "last_mean"))
ALPHA = 0.05

#: The figures docs/analysis.md shows, from the report's figures/ folder.
FIGURES = ("convergence.png", "validation_by_day.png")
SHORT = {"baseline": "baseline", "best": "best", "last_mean": "last mean"}


def p_text(p: float) -> str:
    """A p-value as the page writes it: ``0.028``, ``< 0.001``, ``1``."""
    if not math.isfinite(p):
        return "—"
    if p < 0.001:
        return "< 0.001"
    return "1" if p >= 0.9995 else f"{p:.3f}"


def p_eq(p: float) -> str:
    """``p = 0.028`` or ``p < 0.001``."""
    text = p_text(p)
    return f"p {text}" if text.startswith("<") else f"p = {text}"


def span(values: Any, digits: int = 2, scale: float = 1.0) -> str:
    """``a–b`` (or ``a``) of the finite values, ``digits`` decimals."""
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float) * scale
    lo, hi = f"{v.min():.{digits}f}", f"{v.max():.{digits}f}"
    return lo if lo == hi else f"{lo}–{hi}"


def names(items: list[str]) -> str:
    """``S1``, ``S1 and S2``, ``S1, S2 and S3``; ``none`` for no items."""
    if not items:
        return "none"
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def point(h: float, k: float) -> str:
    """A stiffness (hip, knee) in whole Nm/rad."""
    return f"({h:.0f}, {k:.0f})"


# -- blocks ------------------------------------------------------------------------------
def study_timing(runs: Runs) -> str:
    """How long the study and its analysis took here (measured)."""
    s = runs.study
    return (f"Measured by `bench/regenerate_docs.py` ({s.machine}): {s.study_s:.0f} s for "
            f"the study from an empty folder and {s.analysis_s:.0f} s for the analysis.")


def optimisation_table(runs: Runs) -> str:
    """Per participant: best point and cost, its validated cost, the last mean."""
    from hilo_protocol.analysis import stats
    from hilo_protocol.analysis.run import optimisation_summary

    assert (CONTROLLERS, PAIRS, ALPHA) == (stats.CONTROLLERS, stats.PAIRS, stats.ALPHA)
    summary = optimisation_summary(runs.study.analysis.study)
    rows = ["| participant | best (hip, knee) Nm/rad | best cost (optimisation) "
            "| best, validated on the last day | last mean (hip, knee) |",
            "|---|---|---|---|---|"]
    for _, r in summary.iterrows():
        rows.append(f"| {r['participant']} | {point(r['best_k_hip'], r['best_k_knee'])} "
                    f"| {r['best_cost']:.2f} | {r['best_validated_cost']:.2f} "
                    f"| {point(r['last_mean_k_hip'], r['last_mean_k_knee'])} |")
    return "\n".join(rows)


def _sphericity(e: Any) -> str:
    if e.mauchly_w is None:
        return "two levels"
    if e.mauchly_p is None or not math.isfinite(e.mauchly_p):
        return f"Mauchly not computable; GG ε = {e.eps_gg:.2f}, applied"
    return (f"Mauchly W = {e.mauchly_w:.2f}, {p_eq(e.mauchly_p)}; GG ε = {e.eps_gg:.2f}, "
            + ("applied" if e.corrected else "not needed"))


def anova_table(runs: Runs) -> str:
    """The two-way and one-way ANOVAs and the Shapiro–Wilk tests."""
    a = runs.study.analysis
    rows = ["| test | statistic | df | p | effect size | sphericity |",
            "|---|---|---|---|---|---|"]
    for e in a.two_way:
        rows.append(f"| two-way, {e.effect} | F = {e.F:.2f} | {e.df1_used:.3g}, "
                    f"{e.df2_used:.3g} | {p_text(e.p)} | ηp² = {e.np2:.2f}, "
                    f"ηG² = {e.ng2:.2g} | {_sphericity(e)} |")
    for e in a.one_way:
        rows.append(f"| one-way, {e.effect} (mean of days) | F = {e.F:.2f} | "
                    f"{e.df1_used:.3g}, {e.df2_used:.3g} | {p_text(e.p)} | "
                    f"ηp² = {e.np2:.2f} | {_sphericity(e)} |")
    for n in a.normality:
        rows.append(f"| Shapiro–Wilk, {n.model} residuals | W = {n.W:.3f} | n = {n.n} "
                    f"| {p_text(n.p)} | | |")
    return "\n".join(rows)


def _pair(ph: pd.DataFrame, family_prefix: str, a: str, b: str, at: str = "all") -> Any:
    rows = ph[ph["family"].str.startswith(family_prefix) & (ph["a"] == a) & (ph["b"] == b)
              & (ph["at"].astype(str) == at)]
    return rows.iloc[0] if len(rows) else None


def posthoc_text(runs: Runs) -> str:
    """The Bonferroni post-hoc tests in two sentences."""
    ph = runs.study.analysis.posthoc
    hits = ph[ph["p_bonf"] < ALPHA]
    head = (f"Post-hoc (Bonferroni): none of the {len(ph)} comparisons reaches p < {ALPHA:g}."
            if hits.empty else
            f"Post-hoc (Bonferroni): {len(hits)} of the {len(ph)} comparisons reach "
            f"p < {ALPHA:g}: " + "; ".join(
                f"{SHORT.get(r['a'], 'day ' + str(r['a']))} vs "
                f"{SHORT.get(r['b'], 'day ' + str(r['b']))} ({r['at']}), "
                f"{p_eq(r['p_bonf'])}" for _, r in hits.iterrows()) + ".")
    parts = []
    for x, y in (("baseline", "best"), ("baseline", "last_mean"), ("best", "last_mean")):
        r = _pair(ph, "controllers (mean", x, y)
        if r is None:
            continue
        first = not parts
        detail = (f"t({r['dof']:.0f}) = {r['t']:.2f}, p = {p_text(r['p_unc'])} uncorrected, "
                  f"{p_text(r['p_bonf'])} corrected, d_z = {r['cohen_dz']:.2f}" if first
                  else f"p = {p_text(r['p_bonf'])} corrected")
        parts.append(f"{SHORT[x]} − {SHORT[y]} = {r['mean_diff']:.2f} ({detail})")
    days = [(c, _pair(ph, "days", "1", "2", c)) for c in CONTROLLERS]
    days = [(c, r) for c, r in days if r is not None]
    text = [head]
    if parts:
        text.append("On the mean of the days: " + "; ".join(parts) + ".")
    if days:
        text.append("Day 1 − day 2: " + ", ".join(
            f"{r['mean_diff']:.2f} ({SHORT[c]}, p = {p_text(r['p_bonf'])} corrected)"
            for c, r in days) + ".")
    return "\n".join(text)


def noise_text(runs: Runs) -> str:
    """Trial-to-trial noise per participant, controller differences against it, power."""
    a = runs.study.analysis
    n = a.noise
    days = n[n["day"] != "both"]
    per = "; ".join(
        f"{p} {span(g['sd_within'])} (CV {span(g['cv_within'], 0, 100)} %)"
        for p, g in days.groupby("participant", sort=True))
    lines = [f"Noise: the trial-to-trial SD over the validation rounds of a day, in cost "
             f"units: {per}."]
    for x, y in PAIRS:
        z = days.pivot(index="participant", columns="day", values=f"z_{x}-{y}")
        both = [p for p, r in z.iterrows() if (r.abs() >= 2).all()]
        one = [f"{p} (day {', '.join(str(d) for d in r.index[r.abs() >= 2])})"
               for p, r in z.iterrows() if (r.abs() >= 2).any() and not (r.abs() >= 2).all()]
        lines.append(f"{SHORT[x].capitalize()} vs {SHORT[y]} is beyond two noise SEs "
                     f"(|z| ≥ 2) on both days for {names(both)}, on one day for "
                     f"{names(one)}.")
    for _, r in a.power.iterrows():
        x, y = r["pair"].split(" − ")
        if (x, y) != ("best", "baseline") or not math.isfinite(r["mdd"]):
            continue
        below = abs(r["mean_diff"]) < r["mdd"]
        lines.append(
            f"Across participants, the SD of the paired difference {SHORT[x]} − {SHORT[y]} "
            f"is {r['sd_diff_between']:.2f}, so with {int(r['n'])} participants a "
            f"Bonferroni-corrected paired t-test has 80 % power only for a mean difference "
            f"of {r['mdd']:.2f} or more: the observed {abs(r['mean_diff']):.2f} is "
            + ("below it — a non-significant post-hoc result is then a lack of power, not "
               "evidence of no difference." if below else "above it."))
    return "\n".join(lines)


def findings_text(runs: Runs) -> str:
    """The run's pattern next to the paper's, and the facts behind it."""
    a = runs.study.analysis
    effects = {e.effect: e for e in a.two_way}
    u = a.units[a.units["condition"].isin(CONTROLLERS)]
    wide = u.pivot_table(index=["participant", "condition"], columns="day", values="cost")
    lines = []

    def verdict(name: str) -> str:
        e = effects.get(name)
        if e is None:
            return f"the {name} effect was not tested"
        return (f"the {name} effect is {'significant' if e.significant else 'not significant'}"
                f" (F({e.df1_used:.3g}, {e.df2_used:.3g}) = {e.F:.2f}, {p_eq(e.p)})")

    day, ctrl = effects.get("day"), effects.get("controller")
    same = (day is not None and ctrl is not None and day.significant and not ctrl.significant)
    lines.append("The paper found a significant improvement from day 1 to day 2 with every "
                 "controller and no difference between controllers. In this run "
                 f"{verdict('day')} and {verdict('controller')}: "
                 + ("the paper's pattern." if same else "not the paper's pattern."))
    if 1 in wide.columns and 2 in wide.columns:
        lower = int((wide[2] < wide[1]).sum())
        lines.append(f"Costs are lower on day 2 in {lower} of the {len(wide)} participant × "
                     "controller cells.")
    both = a.noise[a.noise["day"] == "both"].set_index("participant")
    for x in ("best", "last_mean"):
        diff = both[f"diff_{x}-baseline"]
        cheaper = int((diff < 0).sum())
        beyond = [p for p, z in both[f"z_{x}-baseline"].items()
                  if z <= -2 and diff[p] < 0]
        lines.append(f"On the mean of the days, {SHORT[x]} is cheaper than the baseline for "
                     f"{cheaper} of {len(both)} participants, beyond their noise for "
                     f"{names(beyond)}.")
    from hilo_protocol.analysis.run import optimisation_summary

    s = optimisation_summary(a.study)
    validation = a.study.validation()
    k0 = float(validation[validation["condition"] == "baseline"]["k_knee"].iloc[0])
    trials = a.study.all_trials()
    evaluations = trials[(trials["phase"] == "optimisation")].groupby("participant").size()
    above = int((s["last_mean_k_knee"] > k0).sum())
    stiffer = [r["participant"] for _, r in s.iterrows()
               if r["last_mean_k_knee"] > r["last_mean_k_hip"]]
    ratio = s["best_validated_cost"] / s["best_cost"]
    lines.append(f"The last means have a knee stiffness above the baseline's {k0:.0f} Nm/rad "
                 f"for {above} of {len(s)} participants (the paper: for most); the knee is "
                 f"stiffer than the hip for {names(stiffer)}. The best point's validated "
                 f"cost is {span(ratio, 1)} times its cost in optimisation: the lowest of "
                 f"{int(evaluations.max())} noisy costs is an optimistic estimate.")
    return "\n".join(lines)


def figures(runs: Runs) -> dict[str, bytes]:
    """docs/figures/*.png: the report's figures of the same name."""
    folder: Path = runs.study.report / "figures"
    return {f"docs/figures/{name}": (folder / name).read_bytes() for name in FIGURES}
