"""Write the report folder: CSV tables, figures (PNG and PDF) and ``report.md``."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pandas as pd

from hilo_protocol import __version__
from hilo_protocol.analysis import figures, validation_figures
from hilo_protocol.analysis.loading import CONDITIONS
from hilo_protocol.analysis.run import Analysis, generations_table, optimisation_summary
from hilo_protocol.analysis.stats import ALPHA, PAIRS, AnovaEffect


def fmt(x: object, digits: int = 3) -> str:
    """A number for a table: ``digits`` significant figures, '—' for missing."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        return f"{float(x):.{digits}g}" if abs(float(x)) < 1e4 else f"{float(x):.0f}"
    return str(x)


def fmt_p(p: float) -> str:
    """``0.008``, ``< 0.001``, or '—'."""
    if p is None or not math.isfinite(p):
        return "—"
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def table(df: pd.DataFrame, columns: dict[str, str]) -> str:
    """A Markdown table of ``df``'s ``columns`` (name → header)."""
    head = "| " + " | ".join(columns.values()) + " |"
    rule = "|" + "|".join("---" for _ in columns) + "|"
    rows = ["| " + " | ".join(r[c] if isinstance(r[c], str) else fmt(r[c]) for c in columns)
            + " |" for _, r in df.iterrows()]
    return "\n".join([head, rule, *rows])


# -- the tables -------------------------------------------------------------------------
def anova_frame(effects: list[AnovaEffect]) -> pd.DataFrame:
    """One row per effect, every number of the ANOVA and its sphericity check."""
    return pd.DataFrame([{
        "model": e.model, "effect": e.effect, "n": e.n, "df1": e.df1, "df2": e.df2,
        "F": e.F, "p_unc": e.p_unc, "mauchly_W": e.mauchly_w, "mauchly_p": e.mauchly_p,
        "eps_gg": e.eps_gg, "gg_corrected": e.corrected, "df1_reported": e.df1_used,
        "df2_reported": e.df2_used, "p": e.p, "np2": e.np2, "ng2": e.ng2,
        "significant": e.significant} for e in effects])


def _level(value: object) -> str:
    """A factor level as the lab writes it: day ``1``, not ``1.0``; controllers as named."""
    text = str(value)
    try:
        number = float(text)
    except ValueError:
        return text
    return str(int(number)) if number.is_integer() else text


def posthoc_frame(posthoc: pd.DataFrame) -> pd.DataFrame:
    """The post-hoc table with its levels (``at``, ``a``, ``b``) as text: days as ``1``."""
    ph = posthoc.copy()
    for column in ("at", "a", "b"):
        if column in ph:
            ph[column] = ph[column].map(_level)
    return ph


def write_tables(a: Analysis, out: Path) -> dict[str, Path]:
    """Every CSV of the report folder; name → path."""
    out.mkdir(parents=True, exist_ok=True)
    frames = {
        "trials": a.study.all_trials(),
        "generations": generations_table(a.study),
        "optimisation": optimisation_summary(a.study),
        "validation_trials": a.study.validation(),
        "validation_units": a.units,
        "anova": anova_frame(a.two_way + a.one_way),
        "normality": pd.DataFrame([vars(n) | {"normal": n.normal} for n in a.normality]),
        "posthoc": posthoc_frame(a.posthoc),
        "noise": a.noise,
        "power": a.power,
    }
    paths = {}
    for name, frame in frames.items():
        paths[name] = out / f"{name}.csv"
        frame.to_csv(paths[name], index=False)
    return paths


def write_figures(a: Analysis, out: Path) -> dict[str, Path]:
    """Every figure (PNG and PDF) in ``out``; name → PNG path."""
    made: dict[str, Path] = {}
    people = a.study.participants
    made["convergence"] = figures.save(figures.convergence_grid(people), out, "convergence")[0]
    made["costs"] = figures.save(figures.costs_grid(people), out, "costs")[0]
    for p in people:
        made[f"convergence_{p.id}"] = figures.save(figures.convergence_figure(p), out,
                                                   f"convergence_{p.id}")[0]
        made[f"costs_{p.id}"] = figures.save(figures.costs_figure(p), out, f"costs_{p.id}")[0]
    units = a.figure_units()
    if not units.empty:
        made["validation_by_day"] = figures.save(
            validation_figures.by_day(units, a.posthoc, a.two_way), out,
            "validation_by_day")[0]
        made["validation_combined"] = figures.save(
            validation_figures.combined(units, a.posthoc, a.one_way), out,
            "validation_combined")[0]
        made["validation_participants"] = figures.save(
            validation_figures.per_participant(a.study.validation(), a.units, a.noise), out,
            "validation_participants")[0]
    return made


# -- report.md --------------------------------------------------------------------------
def _effect_sentence(e: AnovaEffect) -> str:
    df = f"F({fmt(e.df1_used)}, {fmt(e.df2_used)}) = {e.F:.2f}"
    if e.mauchly_w is None:
        spher = "two levels, sphericity holds trivially"
    elif e.mauchly_p is None or not math.isfinite(e.mauchly_p):
        spher = f"Mauchly's test not computable, Greenhouse–Geisser ε = {e.eps_gg:.3f} applied"
    elif e.corrected:
        spher = (f"Mauchly W = {e.mauchly_w:.3f}, p = {fmt_p(e.mauchly_p)}: sphericity "
                 f"violated, Greenhouse–Geisser ε = {e.eps_gg:.3f} applied "
                 f"(uncorrected p = {fmt_p(e.p_unc)})")
    else:
        spher = (f"Mauchly W = {e.mauchly_w:.3f}, p = {fmt_p(e.mauchly_p)}: sphericity not "
                 f"rejected, no correction (GG ε = {e.eps_gg:.3f})")
    verdict = "significant" if e.significant else "not significant"
    return (f"- **{e.effect}**: {df}, p = {fmt_p(e.p)} ({verdict} at α = {ALPHA:g}); "
            f"partial η² = {e.np2:.3f}, generalised η² = {e.ng2:.3f}; {spher}.")


ANOVA_COLUMNS = {"effect": "effect", "F": "F", "df": "df", "p_s": "p", "np2": "ηp²",
                 "ng2": "ηG²", "W": "Mauchly W", "pW": "Mauchly p", "eps_gg": "GG ε",
                 "corr": "correction"}


def _anova_md(effects: list[AnovaEffect]) -> str:
    rows = pd.DataFrame([{
        "effect": e.effect, "F": e.F, "df": f"{fmt(e.df1_used)}, {fmt(e.df2_used)}",
        "p_s": fmt_p(e.p), "np2": e.np2, "ng2": e.ng2,
        "W": fmt(e.mauchly_w) if e.mauchly_w is not None else "n/a (2 levels)",
        "pW": fmt_p(e.mauchly_p) if e.mauchly_p is not None else "n/a",
        "eps_gg": e.eps_gg, "corr": "Greenhouse–Geisser" if e.corrected else "none"}
        for e in effects])
    return table(rows, ANOVA_COLUMNS) + "\n\n" + "\n".join(_effect_sentence(e) for e in effects)


def _validation_md(a: Analysis) -> str:
    u = a.units
    rows = []
    for (person, day), cell in u.groupby(["participant", "day"], sort=True):
        row = {"participant": person, "day": str(day)}
        for c in CONDITIONS:
            v = cell[cell["condition"] == c]
            row[c] = ("—" if v.empty else f"{v['cost'].iloc[0]:.3f} ± "
                      f"{fmt(v['sd'].iloc[0], 2)} (n={int(v['n'].iloc[0])})")
        rows.append(row)
    cols = {"participant": "participant", "day": "day",
            **{c: figures.SHORT[c] for c in CONDITIONS}}
    return table(pd.DataFrame(rows), cols)


def _optimisation_md(a: Analysis) -> str:
    s = optimisation_summary(a.study)
    s["best"] = [f"({fmt(h, 4)}, {fmt(k, 4)})" for h, k in zip(s["best_k_hip"],
                                                               s["best_k_knee"], strict=True)]
    s["last"] = [f"({fmt(h, 4)}, {fmt(k, 4)})" for h, k in
                 zip(s["last_mean_k_hip"], s["last_mean_k_knee"], strict=True)]
    s["sd"] = [f"({fmt(h, 3)}, {fmt(k, 3)})" for h, k in
               zip(s["final_sd_hip"], s["final_sd_knee"], strict=True)]
    return table(s, {"participant": "participant", "days_completed": "days done",
                     "generations": "generations", "best_step": "best trial",
                     "best": "best (hip, knee) Nm/rad", "best_cost": "best cost",
                     "best_validated_cost": "best, validated (last day)",
                     "last": "last mean (hip, knee)", "sd": "last σ·√diag C (hip, knee)"})


def _posthoc_md(a: Analysis) -> str:
    if a.posthoc.empty:
        return "Not run."
    ph = posthoc_frame(a.posthoc)
    ph["at"] = ph["at"].map(lambda v: f"day {v}" if v.isdigit() else figures.SHORT.get(v, v))
    ph["pair"] = [f"{figures.SHORT.get(x, 'day ' + x)} vs {figures.SHORT.get(y, 'day ' + y)}"
                  for x, y in zip(ph["a"], ph["b"], strict=True)]
    ph["p_s"] = ph["p_unc"].map(fmt_p)
    ph["pb"] = ph["p_bonf"].map(fmt_p)
    ph["ss"] = ph["p_bonf"].map(lambda p: validation_figures.stars(p) or "n.s.")
    return table(ph, {"family": "family", "at": "at", "pair": "comparison",
                      "mean_diff": "mean diff (a − b)", "t": "t", "dof": "df",
                      "p_s": "p (uncorrected)", "pb": "p (Bonferroni)",
                      "ss": "significance",
                      "cohen_dz": "Cohen's d_z", "family_size": "tests in family"})


def _noise_md(a: Analysis) -> str:
    if a.noise.empty:
        return "No validation rounds yet."
    n = a.noise.copy()
    cols = {"participant": "participant", "day": "day", "rounds": "rounds",
            "sd_within": "noise SD", "cv_within": "noise CV"}
    for x, y in PAIRS:
        key = f"{x}-{y}"
        n[key] = [f"{fmt(d)} ± {fmt(s)} (z = {fmt(z, 2)})"
                  for d, s, z in zip(n[f"diff_{key}"], n[f"se_{key}"], n[f"z_{key}"],
                                     strict=True)]
        cols[key] = f"{figures.SHORT[x]} − {figures.SHORT[y]} ± SE"
    within = table(n, cols)
    small = sum(int((n[n["day"] != "both"][f"z_{x}-{y}"].abs() < 2).sum()) for x, y in PAIRS)
    total = sum(int(n[n["day"] != "both"][f"z_{x}-{y}"].notna().sum()) for x, y in PAIRS)
    lines = [within, "",
             f"Of the {total} per-day controller differences, {small} are within two noise "
             "SEs (|z| < 2) of zero: for those, that participant's rounds cannot tell the "
             "controllers apart."]
    if not a.power.empty:
        lines += ["", "Across participants (the unit of the ANOVA):", "",
                  table(a.power.assign(pair=[_pair_name(x) for x in a.power["pair"]]),
                        {"pair": "difference", "n": "n", "mean_diff": "mean",
                                  "sd_diff_between": "SD across participants",
                                  "rms_se_noise": "RMS noise SE (within)",
                                  "dz_detectable": "detectable d_z (80 % power)",
                                  "mdd": "minimal detectable difference"}), "",
                  f"The minimal detectable difference is the smallest mean difference a "
                  f"paired t-test at α = {ALPHA:g}/{len(PAIRS)} (Bonferroni) would detect "
                  "with 80 % power given the SD across participants. A mean difference "
                  "below it that is not significant is a lack of power, not evidence of "
                  "no effect. When the SD across participants is close to the RMS noise "
                  "SE, the participants' differences are what trial-to-trial noise alone "
                  "would produce.", "", *_power_sentences(a)]
    return "\n".join(lines)


def _pair_name(pair: str) -> str:
    a, b = pair.split(" − ")
    return f"{figures.SHORT[a]} − {figures.SHORT[b]}"


def _power_sentences(a: Analysis) -> list[str]:
    out = []
    for _, r in a.power.iterrows():
        if not math.isfinite(r["mdd"]):
            continue
        under = abs(r["mean_diff"]) < r["mdd"]
        out.append(f"- {_pair_name(r['pair'])}: mean {fmt(r['mean_diff'])}, minimal "
                   f"detectable {fmt(r['mdd'])} — "
                   + ("smaller than what this study can detect (underpowered for it)"
                      if under else "large enough for this study to detect"))
    return out


def summary_lines(a: Analysis) -> list[str]:
    """The key findings in a few plain lines (top of the report)."""
    lines = []
    for e in a.two_way + a.one_way:
        lines.append(f"- {e.model} ANOVA, {e.effect}: F({fmt(e.df1_used)}, {fmt(e.df2_used)})"
                     f" = {e.F:.2f}, p = {fmt_p(e.p)}"
                     + (" (GG-corrected)" if e.corrected else "")
                     + f", ηp² = {e.np2:.2f} — "
                     + ("significant" if e.significant else "not significant"))
    if not a.posthoc.empty:
        hits = a.posthoc[a.posthoc["p_bonf"] < ALPHA]
        lines.append(f"- post-hoc (Bonferroni): {len(hits)} of {len(a.posthoc)} comparisons "
                     f"with p < {ALPHA:g}" + (": " + "; ".join(
                         f"{r['a']} vs {r['b']} ({r['at']}), p = {fmt_p(r['p_bonf'])}"
                         for _, r in hits.iterrows()) if len(hits) else ""))
    if not lines:
        lines.append("- no ANOVA: " + ("; ".join(a.design.reasons + a.problems) or "no data"))
    return lines


def write_markdown(a: Analysis, out: Path, tables: dict[str, Path],
                   figs: dict[str, Path]) -> Path:
    """``report.md``: data, optimisation, validation, every test, noise, figures, files."""
    s = a.study
    d = a.design
    md = [f"# HILO analysis — {s.name}", "",
          f"From `{s.root}` with hilo-protocol {__version__}, "
          f"{time.strftime('%Y-%m-%d %H:%M')}.", "",
          "## Summary", "", *summary_lines(a), "",
          "## Data", "",
          f"- Participants: {', '.join(p.id for p in s.participants)} "
          f"({len(s.participants)}).",
          *[f"- {p.id}: days completed: {', '.join(map(str, p.days_completed)) or 'none'}; "
            f"{len(p.trials)} "
            f"trials; costs timed from {p.timing}" + "".join(f"; {n}" for n in p.notes)
            for p in s.participants],
          *[f"- Skipped {name}: {why}" for name, why in s.skipped],
          "- Unit of the validation analysis: per participant × day × controller, the "
          "mean cost (Eq. 1) over that day's validation rounds.",
          f"- Analysed: participants {', '.join(d.participants) or 'none'}; days "
          f"{', '.join(map(str, d.days)) or 'none'}.",
          *[f"- Note: {r}" for r in d.reasons],
          *[f"- Problem: {p}" for p in a.problems], "",
          "## Optimisation", "",
          "Best = the optimisation trial of lowest cost; last mean = the CMA-ES mean after "
          "the last generation (the mean path is G1 = m⁰ … G(n+1)). \"Best, validated\" is "
          "the mean cost of the best point in the last day's validation rounds: the lowest "
          "of 7·n noisy costs is optimistic, so expect it to be higher.", "",
          _optimisation_md(a), "",
          f"![convergence](figures/{figs['convergence'].name})", "",
          f"![costs](figures/{figs['costs'].name})", "",
          "## Validation", "",
          "Mean ± SD over rounds (n = rounds) of the cost of each validation condition.", "",
          _validation_md(a) if not a.units.empty else "No validation trial yet.", ""]
    for key in ("validation_by_day", "validation_combined", "validation_participants"):
        if key in figs:
            md += [f"![{key}](figures/{figs[key].name})", ""]
    md += ["## Statistics", "",
           "Controllers compared: baseline, best, last mean (no assistance is only shown). "
           f"α = {ALPHA:g}. When Mauchly's test rejects sphericity (p < α), the p-value and "
           "the degrees of freedom are Greenhouse–Geisser corrected.", ""]
    if a.two_way:
        md += ["### Two-way repeated-measures ANOVA (controller × day)", "",
               _anova_md(a.two_way), ""]
    if a.one_way:
        title = ("mean of the days" if len(d.days) > 1 else f"day {d.days[0]}")
        md += [f"### One-way repeated-measures ANOVA over controller ({title})", "",
               _anova_md(a.one_way), ""]
    if not (a.two_way or a.one_way):
        md += ["The ANOVAs were not run: " + ("; ".join(d.reasons + a.problems)
                                             or "no data") + ".", ""]
    if a.normality:
        md += ["### Normality of the residuals (Shapiro–Wilk)", "",
               "Residuals of the additive model participant + controller (× day).", "",
               *[f"- {n.model}: W = {n.W:.3f}, p = {fmt_p(n.p)}, n = {n.n} — "
                 + ("normality not rejected" if n.normal else "normality rejected: read the "
                    "ANOVA with caution") for n in a.normality], ""]
    md += ["### Post-hoc pairwise comparisons (paired t-tests, Bonferroni)", "",
           _posthoc_md(a), "",
           "## Noise: trial-to-trial variability vs controller differences", "",
           "Noise SD = pooled SD of a controller's cost over the validation rounds of a day "
           "(baseline, best, last mean); SE = the noise SE of the difference of two "
           "controller means; z = difference / SE.", "",
           _noise_md(a), "",
           "## Files", "",
           *[f"- `{p.name}`" for p in tables.values()],
           "- `figures/`: " + ", ".join(f"`{p.name}`" for p in figs.values())
           + " (each also as PDF)", ""]
    path = out / "report.md"
    path.write_text("\n".join(md), encoding="utf-8")
    return path


def write_report(a: Analysis, out: Path) -> Path:
    """The whole report folder; returns the path of ``report.md``."""
    out.mkdir(parents=True, exist_ok=True)
    tables = write_tables(a, out)
    figs = write_figures(a, out / "figures")
    return write_markdown(a, out, tables, figs)
