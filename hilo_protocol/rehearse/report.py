"""The rehearsal report: regret of every optimiser, paired tests, validation power.

:func:`build_report` turns the runs of a rehearsal into one JSON-able dict (written as
``rehearsal.json``), :func:`regret_rows` into the long table ``regret.csv`` (one row per
participant, method and number of evaluations), and :func:`report_lines` into the text
printed at the end of ``hilo-rehearse``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
from scipy import stats

from hilo_protocol.rehearse import power
from hilo_protocol.rehearse.regret import (
    BASELINE,
    TruthTable,
    participant_truth,
    recommendations,
)
from hilo_protocol.rehearse.runs import Run

__all__ = ["RECOMMENDED", "build_report", "regret_rows", "report_lines", "truth_tables"]

#: The project's recommended method (docs/optimizers.md), compared with every other.
RECOMMENDED = "surrogate · recommended"


def _points(runs: list[Run], evaluations: tuple[int, ...]) -> list[tuple[float, float]]:
    app = runs[0].app
    k0 = float(app.controller.baseline_stiffness)
    points = [(k0, k0)]
    for run in runs:
        points += [(float(k[0]), float(k[1])) for k in recommendations(run, evaluations).values()]
    return points


def truth_tables(runs: list[Run], evaluations: tuple[int, ...], jobs: int | None = None,
                 progress: Callable[[int, int], None] | None = None) -> dict[int, TruthTable]:
    """Seed → :class:`TruthTable`, computed in ``jobs`` worker processes (all cores)."""
    by_seed: dict[int, list[Run]] = {}
    for run in runs:
        by_seed.setdefault(run.seed, []).append(run)
    jobs = jobs or os.cpu_count() or 1
    tables: dict[int, TruthTable] = {}
    work = [(group[0].app, _points(group, evaluations)) for group in by_seed.values()]
    if jobs == 1:
        results = (participant_truth(app, pts) for app, pts in work)
        for i, table in enumerate(results, 1):
            tables[table.seed] = table
            if progress:
                progress(i, len(work))
        return tables
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(participant_truth, app, pts) for app, pts in work]
        for i, future in enumerate(futures, 1):
            table = future.result()
            tables[table.seed] = table
            if progress:
                progress(i, len(work))
    return tables


def regret_rows(runs: list[Run], tables: dict[int, TruthTable],
                evaluations: tuple[int, ...]) -> list[dict[str, Any]]:
    """One row per (participant, method, evaluations): stiffness, true cost, regret."""
    rows: list[dict[str, Any]] = []
    done_baseline: set[int] = set()
    for run in runs:
        table = tables[run.seed]
        k0 = float(run.app.controller.baseline_stiffness)
        items = list(recommendations(run, evaluations).items())
        if run.seed not in done_baseline:
            done_baseline.add(run.seed)
            items = [((BASELINE, n), np.array([k0, k0])) for n in evaluations] + items
        for (method, n), k in items:
            rows.append({"participant": run.participant, "seed": run.seed, "method": method,
                         "evaluations": n, "hip": float(k[0]), "knee": float(k[1]),
                         "true_cost": table.costs[(round(float(k[0]), 6),
                                                   round(float(k[1]), 6))],
                         "optimum_cost": table.best_cost, "regret": table.regret(k)})
    return rows


def _summary(values: np.ndarray) -> dict[str, float]:
    q1, med, q3 = np.percentile(values, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3),
            "mean": float(np.mean(values)), "n": len(values)}


def build_report(runs: list[Run], rows: list[dict[str, Any]], evaluations: tuple[int, ...],
                 participants: int = 6, recommended: str = RECOMMENDED) -> dict[str, Any]:
    """Regret table, paired tests against ``recommended`` and validation power."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    regret: dict[str, dict[str, Any]] = {}
    tests: dict[str, dict[str, Any]] = {}
    for n in evaluations:
        by = {m: {r["seed"]: r["regret"] for r in rows if r["method"] == m
                  and r["evaluations"] == n} for m in methods}
        by = {m: v for m, v in by.items() if v}
        common = sorted(set.intersection(*(set(v) for v in by.values()))) if by else []
        regret[str(n)] = {m: _summary(np.array([v[s] for s in common])) for m, v in by.items()}
        if recommended in by and len(common) >= 2:
            ours = np.array([by[recommended][s] for s in common])
            tests[str(n)] = {}
            for m, v in by.items():
                if m == recommended:
                    continue
                other = np.array([v[s] for s in common])
                diff = ours - other
                p = float(stats.wilcoxon(ours, other, alternative="less").pvalue) \
                    if np.any(diff != 0) else 1.0
                tests[str(n)][m] = {"median_difference": float(np.median(diff)),
                                    "wins": int(np.sum(diff < 0)), "losses": int(np.sum(diff > 0)),
                                    "wilcoxon_p_less": p}
        regret[str(n)]["participants"] = len(common)  # type: ignore[assignment]
    return {"evaluations": list(evaluations), "recommended": recommended, "regret": regret,
            "paired_tests": tests, "validation_power": _power(runs, rows, participants)}


def _power(runs: list[Run], rows: list[dict[str, Any]], participants: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    labels = list(dict.fromkeys(r.label for r in runs))
    for label in labels:
        group = [r for r in runs if r.label == label and r.validation]
        if len(group) < 2:
            continue
        app = group[0].app
        days = int(app.protocol.days)
        rounds = int(app.protocol.validation.rounds)
        diffs = power.validation_differences([r.validation for r in group])
        if len(diffs.values) < 2:
            continue
        delta, tau, sw = diffs.components()
        trials = rounds * days
        final = max(r["evaluations"] for r in rows)
        own = [r for r in rows if r["evaluations"] == final and r["method"].startswith(label)
               and r["method"].endswith(("last mean", "recommended"))]
        base = {r["seed"]: r["true_cost"] for r in rows if r["method"] == BASELINE}
        true_rel = [(r["true_cost"] - base[r["seed"]]) / base[r["seed"]] for r in own
                    if r["seed"] in base]
        out[label] = {
            "participants_in_population": len(diffs.values),
            "design": {"participants": participants, "rounds_per_day": rounds, "days": days},
            "observed_mean_difference": delta, "between_sd": tau, "within_sd": sw,
            "true_relative_benefit_median": float(np.median(true_rel)) if true_rel else None,
            "truly_better_share": float(np.mean(np.array(true_rel) < 0)) if true_rel else None,
            "empirical_power": power.empirical_power(diffs, participants),
            "model_power": power.model_power(delta, tau, sw, participants, trials),
            "rounds_per_day_for_80": power.rounds_needed(delta, tau, sw, participants, days),
            "participants_for_80": power.participants_needed(delta, tau, sw, trials),
        }
    return out


def report_lines(report: dict[str, Any]) -> list[str]:
    """The report as plain text lines (what ``hilo-rehearse`` prints)."""
    lines: list[str] = []
    for n in report["evaluations"]:
        table = report["regret"][str(n)]
        lines.append(f"relative regret after {n} evaluations "
                     f"({table.get('participants', 0)} participants): median [IQR]")
        methods = sorted((m for m in table if m != "participants"),
                         key=lambda m: table[m]["median"])
        for m in methods:
            s = table[m]
            mark = "  ← recommended" if m == report["recommended"] else ""
            test = report["paired_tests"].get(str(n), {}).get(m)
            extra = "" if test is None else (
                f"   vs recommended: {test['wins']} wins / {test['losses']} losses, "
                f"Wilcoxon p = {test['wilcoxon_p_less']:.2g}")
            lines.append(f"  {m:<34} {s['median']:7.3f} [{s['q1']:.3f}, {s['q3']:.3f}]"
                         f"{mark}{extra}")
    for label, p in report["validation_power"].items():
        d = p["design"]
        lines.append(f"validation power · {label}: {d['participants']} participants × "
                     f"{d['rounds_per_day']} rounds × {d['days']} days, last_mean vs baseline")
        lines.append(f"  observed difference {p['observed_mean_difference']:+.3f} "
                     f"(between-participant sd {p['between_sd']:.3f}, round sd "
                     f"{p['within_sd']:.3f}); true benefit median "
                     f"{_pct(p['true_relative_benefit_median'])}, truly better for "
                     f"{_pct(p['truly_better_share'], signed=False)} of participants")
        rounds = p["rounds_per_day_for_80"]
        people = p["participants_for_80"]
        lines.append(f"  power {p['empirical_power']:.2f} (resampled), "
                     f"{p['model_power']:.2f} (model); 80 % needs "
                     f"{'no number of rounds ≤ 50' if rounds is None else f'{rounds} rounds a day'}"
                     f" or {'> 1000' if people is None else people} participants")
    return lines


def _pct(value: float | None, signed: bool = True) -> str:
    if value is None:
        return "-"
    return f"{100 * value:+.1f} %" if signed else f"{100 * value:.0f} %"
