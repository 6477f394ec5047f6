"""docs/optimizers.md's generated blocks: the optimiser benchmark on two populations.

From bench/bench_optimizers.py's :func:`run_population` (``hilo-rehearse``'s report):
the regret table of the held-out population (V51–V100) and of the default one (V1–V50),
which method wins, the validation power, and the benchmark's timing (measured).
"""

from __future__ import annotations

import math
from typing import Any

from docs_runs import CHOSEN_SEED, HELD_OUT_SEED, Runs, machine

#: hilo-rehearse's method labels → the names the page uses, in the page's row order.
METHODS = {
    "surrogate · recommended": "surrogate · recommended",
    "cmaes/pycma · last mean": "pycma defaults · last mean",
    "cmaes_noise/pycma · last mean": "pycma + noise handler · last mean",
    "cmaes_noise/pycma · best observed": "pycma + noise handler · best observed",
    "tpe · recommended": "Optuna TPE · recommended (= best observed)",
    "cmaes/paper · best observed": "paper CMA-ES · best observed",
    "cmaes/paper · last mean": "paper CMA-ES · last mean",
    "cmaes/pycma · best observed": "pycma defaults · best observed",
    "fixed K0": "fixed K0",
}
#: Rows left out when they equal their twin: TPE recommends its best observed trial;
#: the surrogate walks the paper's CMA-ES trials, so its best observed trial is theirs.
TWINS = {"tpe · best observed": "tpe · recommended",
         "surrogate · best observed": "cmaes/paper · best observed"}
#: Optimiser labels of the validation power → the page's names.
OPTIMIZERS = {"surrogate": "surrogate", "cmaes/paper": "paper CMA-ES",
              "cmaes/pycma": "pycma defaults", "cmaes_noise/pycma": "pycma + noise handler",
              "tpe": "Optuna TPE"}


def p_text(p: float) -> str:
    """``p = 0.019`` or ``p < 0.001``."""
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


def population_name(first: int, n: int) -> str:
    """``V51–V100``."""
    return f"V{first}–V{first + n - 1}"


def _methods(report: dict[str, Any]) -> list[str]:
    """The methods to show, in the page's order (unknown ones last, by their label)."""
    found: list[str] = []
    for n in report["evaluations"]:
        found += [m for m in report["regret"][str(n)] if m != "participants"]
    found = list(dict.fromkeys(found))
    shown = []
    for m in found:
        twin = TWINS.get(m)
        if twin in found and all(report["regret"][str(n)].get(m) ==
                                 report["regret"][str(n)].get(twin)
                                 for n in report["evaluations"]):
            continue
        shown.append(m)
    order = list(METHODS)
    return sorted(shown, key=lambda m: (order.index(m) if m in order else len(order), m))


def regret_table(report: dict[str, Any]) -> str:
    """Median [IQR] regret and paired tests after each number of evaluations."""
    recommended = report["recommended"]
    counts = report["evaluations"]
    head = "| method | " + " | ".join(f"after {n}: median [IQR] | wins/losses, p"
                                      for n in counts) + " |"
    rows = [head, "|---|" + "---|---|" * len(counts)]
    for m in _methods(report):
        name = METHODS.get(m, m)
        cells = []
        for n in counts:
            s = report["regret"][str(n)].get(m)
            if s is None:
                cells += ["—", "—"]
                continue
            median = f"{s['median']:.3f}"
            if m == recommended:
                cells += [f"**{median}** [{s['q1']:.3f}, {s['q3']:.3f}]", "—"]
                continue
            t = report["paired_tests"].get(str(n), {}).get(m)
            cells += [f"{median} [{s['q1']:.3f}, {s['q3']:.3f}]",
                      "—" if t is None else
                      f"{t['wins']}/{t['losses']}, {p_text(t['wilcoxon_p_less'])}"]
        label = f"**{name}**" if m == recommended else name
        rows.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def _verdict(report: dict[str, Any]) -> list[str]:
    """Per number of evaluations: the lowest median, and the recommended method against
    the others shown in the table."""
    recommended = report["recommended"]
    shown = set(_methods(report))
    out = []
    for n in report["evaluations"]:
        table = {m: s for m, s in report["regret"][str(n)].items()
                 if m != "participants" and m in shown}
        best = min(table, key=lambda m: table[m]["median"])
        tests = {m: t for m, t in report["paired_tests"].get(str(n), {}).items()
                 if m in shown}
        beaten = [m for m, t in tests.items() if t["wilcoxon_p_less"] < 0.05]
        line = (f"- After {n} evaluations: the lowest median regret is "
                f"`{METHODS.get(best, best)}`'s ({table[best]['median']:.3f}); "
                f"`{METHODS.get(recommended, recommended)}` is better than {len(beaten)} "
                f"of the {len(tests)} others at p < 0.05")
        if tests:
            closest = max(tests, key=lambda m: tests[m]["wilcoxon_p_less"])
            line += (f" (the closest: `{METHODS.get(closest, closest)}`, "
                     f"{p_text(tests[closest]['wilcoxon_p_less'])})")
        out.append(line + ".")
    return out


def _population_block(runs: Runs, first: int) -> str:
    run = runs.population(first)
    participants = run.report["regret"][str(run.report["evaluations"][0])]["participants"]
    return "\n".join([
        f"Population {population_name(first, run.participants)}: {run.participants} "
        f"virtual participants × {len(run.optimizers)} optimisers, {participants} scored "
        f"(`--first-seed {first}`).", "", regret_table(run.report), "",
        *_verdict(run.report)])


def held_out_table(runs: Runs) -> str:
    """The held-out population's table and verdict (nothing was chosen on it)."""
    return _population_block(runs, HELD_OUT_SEED)


def chosen_table(runs: Runs) -> str:
    """The default population's table and verdict (the surrogate's settings were chosen
    on it)."""
    return _population_block(runs, CHOSEN_SEED)


def _pct(value: float | None, signed: bool = True) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{100 * value:+.0f} %" if signed else f"{100 * value:.0f} %"


def power_table(runs: Runs) -> str:
    """The validation power of every optimiser's runs on the held-out population."""
    held = runs.population(HELD_OUT_SEED)
    power = held.report["validation_power"]
    if not power:
        return "No validation power: no optimiser's runs have two participants validated."
    design = next(iter(power.values()))["design"]
    rows = [f"Validation power of the paper's design ({design['participants']} participants "
            f"× {design['rounds_per_day']} rounds × {design['days']} days, last mean vs "
            f"baseline, α = 0.05/3), population "
            f"{population_name(HELD_OUT_SEED, held.participants)}:", "",
            "| optimiser | power, resampled | power, model | truly better than K0 "
            "| median true benefit | sd between / within participants | rounds a day "
            "for 80 % | participants for 80 % |",
            "|---|---|---|---|---|---|---|---|"]
    for label, p in power.items():
        rounds = p["rounds_per_day_for_80"]
        people = p["participants_for_80"]
        rows.append(
            f"| {OPTIMIZERS.get(label, label)} | {p['empirical_power']:.2f} | "
            f"{p['model_power']:.2f} | {_pct(p['truly_better_share'], signed=False)} | "
            f"{_pct(p['true_relative_benefit_median'])} | {p['between_sd']:.2f} / "
            f"{p['within_sd']:.2f} | {'> 50' if rounds is None else rounds} | "
            f"{'> 1000' if people is None else people} |")
    low = all(p["model_power"] < 0.8 for p in power.values())
    better = all((p["truly_better_share"] or 0) > 0.5 for p in power.values())
    if low and better:
        rows += ["", "For every optimiser the design's power is below 80 % although the "
                 "optimised controller is truly better than K0 for most participants: a "
                 "null validation result is then a lack of power, not of benefit."]
    return "\n".join(rows)


def _timing(runs: Runs, first: int) -> str:
    run = runs.population(first)
    return (f"Time, measured by `bench/regenerate_docs.py` ({machine(run.load)}; joblib, "
            f"`record=false`): {run.studies} two-day studies in {run.wall_s:.0f} s wall "
            f"({run.real_s / run.wall_s:,.0f}× real time), then {run.score_s:.0f} s of true "
            "costs.")


def held_out_timing(runs: Runs) -> str:
    """How long the held-out population took (measured, not checked)."""
    return _timing(runs, HELD_OUT_SEED)


def chosen_timing(runs: Runs) -> str:
    """How long the default population took (measured, not checked)."""
    return _timing(runs, CHOSEN_SEED)
