"""Calibration of the simulated participant to the paper's text: every target, measured.

Two kinds of measurement, both with the shipped defaults (the paper's controller and
cost, ``participant.model``'s default) plus any ``--set key=value`` overrides:

* **Truth** over a population of virtual participants (seeds ``--first-seed`` …,
  ``--population`` of them): the noise-free cost of :mod:`hilo_protocol.sim.truth` at
  ``K0`` and at each participant's true optimum (grid of ``--grid-step`` Nm/rad, then
  pattern search), split into Eq. 1's three terms.
* **Studies**: ``--studies`` independent six-participant, two-day studies of the paper's
  protocol (study ``i`` plays seeds ``1001 + 6i`` … ``1006 + 6i``; study 0 is the shipped
  S1–S6), run in this process through the engine with ``record=false``; the paper's
  two-way RM-ANOVA (controller × day) on each study's validation trials, the learning
  between days and the variability of the cost.

    python bench/bench_calibration.py                          # the full run (minutes)
    python bench/bench_calibration.py --population 12 --studies 4 --grid-step 100
    python bench/bench_calibration.py --markdown               # the table for docs/
    python bench/bench_calibration.py --set participant.model=guidance

Prints every target, the sentence of the paper (or of the design notes) it comes from,
the measured value and pass/fail. :func:`markdown` renders the same as a table.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from hilo_protocol.config.build import build_cost_weights
from hilo_protocol.config.load import register_shipped_groups, validate
from hilo_protocol.config.schema import AppConfig
from hilo_protocol.cost import TrialCost
from hilo_protocol.rehearse.regret import truth_context
from hilo_protocol.resources import conf_dir

#: Seed of participant ``j`` (1–6) of study ``i``: ``STUDY_SEED + 6·i + j``; study 0 is
#: the shipped S1–S6 (seeds 1001–1006).
STUDY_SEED = 1000
PARTICIPANTS_PER_STUDY = 6
#: The four outcomes of a study's two-way ANOVA: (day significant, controller significant).
PATTERNS = {
    (True, False): "day only (the paper's)",
    (True, True): "day and controller",
    (False, True): "controller only",
    (False, False): "neither",
}


# -- configuration ----------------------------------------------------------------------
def app_config(seed: int, data_dir: Path | str = "data", overrides: Sequence[str] = ()
               ) -> AppConfig:
    """The CLI's config for virtual participant ``seed`` (shipped defaults + overrides)."""
    from hydra import compose, initialize_config_dir

    register_shipped_groups()
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose("config", overrides=["+participant=virtual", f"participant.seed={seed}",
                                           "day=1", "console=plain", "record=false",
                                           f"data_dir={data_dir}", *overrides])
    return validate(cfg, [])


# -- truth over a population ------------------------------------------------------------
@dataclass(frozen=True)
class TruthRow:
    """One virtual participant's noise-free landscape, where it matters."""

    seed: int
    optimum: tuple[float, float]
    at_optimum: TrialCost
    at_baseline: TrialCost
    unassisted: float


def participant_truth(seed: int, overrides: Sequence[str], grid_step: float,
                      n_trials: int) -> TruthRow:
    """:class:`TruthRow` of ``seed`` (the truth the regret benchmark uses)."""
    from hilo_protocol.sim.truth import expected_terms, true_optimum

    app = app_config(seed, overrides=overrides)
    ctx = truth_context(app)
    kw: dict[str, Any] = dict(weights=build_cost_weights(app), n_trials=n_trials,
                              untrained_stiffness=app.participant.untrained_stiffness)
    top = ctx.limits.max_stiffness
    grid = tuple(float(k) for k in np.arange(0.0, top + 1e-9, grid_step))
    optimum, _ = true_optimum(seed, ctx, grid, **kw)
    k0 = app.controller.baseline_stiffness
    return TruthRow(
        seed=seed, optimum=optimum,
        at_optimum=expected_terms(seed, optimum, ctx, **kw),
        at_baseline=expected_terms(seed, (k0, k0), ctx, **kw),
        unassisted=expected_terms(seed, (k0, k0), ctx, assisted=False, **kw).total)


# -- studies ----------------------------------------------------------------------------
@contextlib.contextmanager
def _quiet_logs() -> Iterator[None]:
    logging.disable(logging.WARNING)
    try:
        yield
    finally:
        logging.disable(logging.NOTSET)


def run_participant(seed: int, root: str, overrides: Sequence[str]) -> pd.DataFrame:
    """Both days of the paper's protocol for virtual participant ``seed`` (in process,
    ``record=false``); its trials.csv with a ``participant`` column."""
    from hilo_protocol.engine import session

    app = app_config(seed, root, overrides)
    with _quiet_logs():
        for day in range(1, app.protocol.days + 1):
            code = session.run_session(dataclasses.replace(app, day=day))
            if code != 0:
                raise RuntimeError(f"seed {seed} day {day}: exit code {code}")
    csv = next(Path(root).glob(f"*/{app.participant.id}/trials.csv"))
    return pd.read_csv(csv).assign(participant=app.participant.id, seed=seed)


@dataclass
class StudyResult:
    """One six-participant study: its trials and its two-way ANOVA."""

    index: int
    trials: pd.DataFrame
    day_p: float
    controller_p: float
    interaction_p: float

    @property
    def pattern(self) -> tuple[bool, bool]:
        """(day effect significant, controller effect significant) at α = .05."""
        return self.day_p < 0.05, self.controller_p < 0.05


def analyse_study(index: int, trials: pd.DataFrame) -> StudyResult:
    """The paper's two-way RM-ANOVA (controller × day) on a study's validation trials."""
    from hilo_protocol.analysis import stats

    validation = trials[trials["phase"] == "validation"]
    units = stats.validation_units(validation)
    chosen = stats.design(units)
    if chosen.two_way is None:
        raise RuntimeError(f"study {index}: no two-way design ({'; '.join(chosen.reasons)})")
    effects = {e.effect: e.p for e in stats.two_way_anova(chosen.two_way)}
    return StudyResult(index, trials, effects["day"], effects["controller"],
                       effects["controller × day"])


def run_studies(count: int, overrides: Sequence[str], jobs: int = 1) -> list[StudyResult]:
    """``count`` studies (seeds by :data:`STUDY_SEED`), ``jobs`` processes."""
    # in memory where there is a tmpfs: the journal's fsyncs are then free
    shm = "/dev/shm" if os.access("/dev/shm", os.W_OK) else None
    root = Path(tempfile.mkdtemp(prefix="hilo-calibration-", dir=shm))
    seeds = [STUDY_SEED + PARTICIPANTS_PER_STUDY * i + j for i in range(count)
             for j in range(1, PARTICIPANTS_PER_STUDY + 1)]
    try:
        if jobs > 1:
            with ProcessPoolExecutor(max_workers=jobs) as pool:
                tables = list(pool.map(run_participant, seeds, [str(root)] * len(seeds),
                                       [tuple(overrides)] * len(seeds)))
        else:
            tables = [run_participant(s, str(root), overrides) for s in seeds]
    finally:
        shutil.rmtree(root, ignore_errors=True)
    out = []
    for i in range(count):
        part = tables[PARTICIPANTS_PER_STUDY * i: PARTICIPANTS_PER_STUDY * (i + 1)]
        out.append(analyse_study(i, pd.concat(part, ignore_index=True)))
    return out


# -- targets ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Result:
    """One target: what is asked, where it comes from, what was measured."""

    target: str
    source: str  # the sentence of the paper (or the design notes) it comes from
    measured: str
    passed: bool | None  # None: reported, no pass/fail


PAPER_WEIGHTS = ('"the weights … were heuristically defined to prioritise tracking '
                 'performance and keep the contribution of the third cost … to approximately '
                 '10% of the objective function value (w=[3, 1, 0.1])" (Sec. II)')
PAPER_KNEE = ('"In most cases this led to an assistive controller which included a higher '
              'stiffness at the knee joint compared to both the hip joint and the baseline '
              'stiffness" (Sec. IV-E)')
PAPER_DISTINCT = ('"the CMA-ES appears to converge to a unique set of stiffnesses for each '
                  'individual" (Abstract)')
PAPER_FINDINGS = ('"the performance of the subjects has significantly improved from day 1 to '
                  'day 2 with all controllers … However, no significant differences were '
                  'observed between … the baseline stiffness, the optimised stiffness or the '
                  'stiffness at the last mean point" (Sec. IV-E)')
PAPER_VARIABILITY = ('"High performance variability was observed both between and within '
                     'subjects" (Sec. IV-E)')
PAPER_LEARNING = ('"time-dependent changes in human behaviour due to fatigue, concentration '
                  'and/or motor learning" (Sec. I); day-2 improvement (Sec. IV-E)')


def _shares(costs: Sequence[TrialCost]) -> dict[str, np.ndarray]:
    total = np.array([c.total for c in costs])
    return {"effort": np.array([c.effort for c in costs]) / total,
            "tracking": np.array([c.tracking for c in costs]) / total,
            "stiffness": np.array([c.stiffness for c in costs]) / total}


def _pct(x: float) -> str:
    return f"{100 * x:.0f} %"


def composition_results(rows: Sequence[TruthRow], where: str) -> list[Result]:
    """The stiffness term's share (median in 5–20 %) and no term above 80 % for the
    median participant, at ``K0`` or at the optimum."""
    costs = [r.at_baseline if where == "K0" else r.at_optimum for r in rows]
    shares = _shares(costs)
    med = {k: float(np.median(v)) for k, v in shares.items()}
    lo, hi = (float(np.percentile(shares["stiffness"], q)) for q in (10, 90))
    return [
        Result(f"stiffness term at {where}: median share in 5–20 % (≈ 10 %)", PAPER_WEIGHTS,
               f"{_pct(med['stiffness'])} (10–90 %: {_pct(lo)}–{_pct(hi)}; "
               f"n = {len(rows)})", 0.05 <= med["stiffness"] <= 0.20),
        Result(f"no term above 80 % at {where} (median shares)", PAPER_WEIGHTS,
               f"effort {_pct(med['effort'])}, tracking {_pct(med['tracking'])}, "
               f"stiffness {_pct(med['stiffness'])}", max(med.values()) <= 0.80),
    ]


def optimum_results(rows: Sequence[TruthRow], baseline: float) -> list[Result]:
    """Distinct, interior, knee-stiffer optima."""
    opt = np.array([r.optimum for r in rows])
    n = len(rows)
    knee_hip = float(np.mean(opt[:, 1] > opt[:, 0]))
    knee_k0 = float(np.mean(opt[:, 1] > baseline))
    zero = float(np.mean((opt[:, 0] == 0.0) & (opt[:, 1] == 0.0)))
    d = np.sqrt(((opt[:, None, :] - opt[None, :, :]) ** 2).sum(-1))
    pairwise = float(np.median(d[np.triu_indices(n, 1)])) if n > 1 else 0.0
    distinct = len({(round(h / 25), round(k / 25)) for h, k in opt})
    return [
        Result("distinct optima per participant (median distance between two "
               "participants' optima ≥ 50 Nm/rad)", PAPER_DISTINCT,
               f"median distance {pairwise:.0f} Nm/rad; {distinct} distinct of {n} "
               f"(25-Nm/rad cells); hip {np.median(opt[:, 0]):.0f} "
               f"[{np.percentile(opt[:, 0], 10):.0f}–{np.percentile(opt[:, 0], 90):.0f}], "
               f"knee {np.median(opt[:, 1]):.0f} "
               f"[{np.percentile(opt[:, 1], 10):.0f}–{np.percentile(opt[:, 1], 90):.0f}]",
               pairwise >= 50.0),
        Result("knee stiffer than the hip at the optimum in most (> 50 %)", PAPER_KNEE,
               f"{_pct(knee_hip)} of {n}", knee_hip > 0.5),
        Result(f"knee stiffer than K0 = {baseline:.0f} at the optimum in most (> 50 %)",
               PAPER_KNEE, f"{_pct(knee_k0)} of {n}", knee_k0 > 0.5),
        Result("K = 0 the true optimum for at most 10 %", PAPER_KNEE,
               f"{_pct(zero)} of {n}", zero <= 0.10),
    ]


def anova_results(studies: Sequence[StudyResult]) -> list[Result]:
    """How often each outcome of the paper's two-way ANOVA occurs."""
    n = len(studies)
    counts = {pat: sum(s.pattern == pat for s in studies) for pat in PATTERNS}
    text = "; ".join(f"{PATTERNS[p]} {c}/{n}" for p, c in counts.items())
    paper = counts[(True, False)]
    others = max(c for p, c in counts.items() if p != (True, False))
    s0 = studies[0] if studies else None
    shipped = (f"; study 0 (S1–S6): day p = {s0.day_p:.3f}, controller p = "
               f"{s0.controller_p:.3f}" if s0 else "")
    return [Result("the paper's outcome (significant day effect, no significant controller "
                   "effect) the most frequent of the four over the studies",
                   PAPER_FINDINGS, text + shipped, n > 0 and paper > others)]


def _validation_units(studies: Sequence[StudyResult]) -> pd.DataFrame:
    trials = pd.concat([s.trials.assign(study=s.index) for s in studies], ignore_index=True)
    val = trials[trials["phase"] == "validation"]
    return val.groupby(["study", "participant", "day", "condition"])["cost"].agg(
        ["mean", "std"]).reset_index()


def variability_results(studies: Sequence[StudyResult]) -> list[Result]:
    """Within- and between-participant CV of the validation cost."""
    units = _validation_units(studies)
    assisted = units[units["condition"] != "no_assistance"]
    within = (assisted["std"] / assisted["mean"]).to_numpy()
    per = assisted.groupby(["study", "participant"])["mean"].mean().reset_index()
    between = per.groupby("study")["mean"].agg(lambda v: v.std(ddof=1) / v.mean()).to_numpy()
    w, b = float(np.median(within)), float(np.median(between))
    wide = assisted.pivot_table(index=["study", "participant", "day"], columns="condition",
                                values="mean")
    gain = {c: float(np.median(wide[c] / wide["baseline"] - 1.0)) for c in ("best", "last_mean")}
    return [
        Result("validation cost of the optimised controllers vs the baseline (reported)",
               PAPER_FINDINGS,
               f"best {100 * gain['best']:+.0f} %, last mean {100 * gain['last_mean']:+.0f} % "
               f"(median over participant-days)", None),
        Result("within-participant CV of the cost (3 validation rounds, same controller "
               "and day): median ≥ 5 %", PAPER_VARIABILITY,
               f"median {_pct(w)} (10–90 %: {_pct(np.percentile(within, 10))}–"
               f"{_pct(np.percentile(within, 90))})", w >= 0.05),
        Result("between-participant CV of the cost (participants' mean validation cost, "
               "per study): median ≥ within", PAPER_VARIABILITY,
               f"median {_pct(b)} (10–90 %: {_pct(np.percentile(between, 10))}–"
               f"{_pct(np.percentile(between, 90))})", b >= w),
    ]


def learning_results(studies: Sequence[StudyResult]) -> list[Result]:
    """Costs lower on day 2 (familiarisation, validation) and within day 1."""
    trials = pd.concat([s.trials.assign(study=s.index) for s in studies], ignore_index=True)
    keys = ["study", "participant"]
    fam = trials[trials["phase"] == "familiarisation"].pivot_table(
        index=keys, columns="day", values="cost")
    val = trials[(trials["phase"] == "validation") & (trials["condition"] != "no_assistance")]
    val = val.pivot_table(index=keys, columns="day", values="cost")
    base = trials[(trials["phase"] == "validation") & (trials["condition"] == "baseline")
                  & (trials["day"] == 1)].groupby(keys)["cost"].mean()
    fam_ratio = (fam[2] / fam[1]).to_numpy()
    val_ratio = (val[2] / val[1]).to_numpy()
    within = (base / fam[1].reindex(base.index)).to_numpy()
    none_best = _none_cheapest(trials)
    return [
        Result("familiarisation cost lower on day 2 (most participants)", PAPER_LEARNING,
               f"{_pct(np.mean(fam_ratio < 1))} of participants; day 2 / day 1 median "
               f"{np.median(fam_ratio):.2f}", float(np.mean(fam_ratio < 1)) > 0.5),
        Result("validation cost lower on day 2 (most participants; mean of the three "
               "assisted controllers)", PAPER_FINDINGS,
               f"{_pct(np.mean(val_ratio < 1))} of participants; day 2 / day 1 median "
               f"{np.median(val_ratio):.2f}", float(np.mean(val_ratio < 1)) > 0.5),
        Result("learning within day 1: baseline validation (end of the day) below the "
               "familiarisation at the same K0 (start)", PAPER_LEARNING,
               f"{_pct(np.mean(within < 1))} of participants; ratio median "
               f"{np.median(within):.2f}", float(np.mean(within < 1)) > 0.5),
        Result("no assistance the cheapest validation condition (reported)",
               "validation includes a trial with no assistance (Sec. IV-C)",
               none_best, None),
    ]


def _none_cheapest(trials: pd.DataFrame) -> str:
    val = trials[trials["phase"] == "validation"]
    means = val.groupby(["study", "participant", "day", "condition"])["cost"].mean().unstack()
    cheapest = means.idxmin(axis=1)
    return f"{int((cheapest == 'no_assistance').sum())} of {len(cheapest)} participant-days"


def truth_results(rows: Sequence[TruthRow], baseline: float) -> list[Result]:
    """Every target measured on the population's truth."""
    unassisted = np.array([r.unassisted / r.at_baseline.total for r in rows])
    return [*composition_results(rows, "K0"), *composition_results(rows, "the optimum"),
            *optimum_results(rows, baseline),
            Result("no assistance vs K0, noise-free (reported)", "—",
                   f"cost ratio median {np.median(unassisted):.2f} "
                   f"(10–90 %: {np.percentile(unassisted, 10):.2f}–"
                   f"{np.percentile(unassisted, 90):.2f})", None)]


def study_results(studies: Sequence[StudyResult]) -> list[Result]:
    """Every target measured on the simulated studies."""
    return [*anova_results(studies), *variability_results(studies),
            *learning_results(studies)]


# -- output -----------------------------------------------------------------------------
def _mark(passed: bool | None) -> str:
    return "—" if passed is None else ("pass" if passed else "FAIL")


def markdown(results: Sequence[Result]) -> str:
    """The results as a markdown table: target, paper sentence, measured, pass/fail."""
    lines = ["| target | from | measured | |", "|---|---|---|---|"]
    for r in results:
        cells = [r.target, r.source, r.measured, _mark(r.passed)]
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


def load_results(path: Path | str) -> list[Result]:
    """The results a ``--json`` run wrote."""
    return [Result(**r) for r in json.loads(Path(path).read_text())["results"]]


def text(results: Sequence[Result]) -> str:
    """The results as plain text, one block per target."""
    out = []
    for r in results:
        out.append(f"[{_mark(r.passed):>4}] {r.target}\n       measured: {r.measured}\n"
                   f"       from: {r.source}")
    return "\n".join(out) + "\n"


def measure(population: int, first_seed: int, studies: int, overrides: Sequence[str],
            grid_step: float, n_trials: int, jobs: int) -> tuple[list[Result], dict[str, Any]]:
    """Every target; and the run's settings and timings."""
    t0 = time.perf_counter()
    seeds = list(range(first_seed, first_seed + population))
    args = ([tuple(overrides)] * len(seeds), [grid_step] * len(seeds), [n_trials] * len(seeds))
    if jobs > 1 and seeds:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            rows = list(pool.map(participant_truth, seeds, *args))
    else:
        rows = [participant_truth(s, *a) for s, *a in zip(seeds, *args, strict=True)]
    t1 = time.perf_counter()
    runs = run_studies(studies, overrides, jobs) if studies else []
    t2 = time.perf_counter()
    baseline = app_config(first_seed, overrides=overrides).controller.baseline_stiffness
    results = [*(truth_results(rows, baseline) if rows else []),
               *(study_results(runs) if runs else [])]
    info = {"population": f"V{first_seed}–V{first_seed + population - 1}",
            "studies": studies, "overrides": list(overrides), "grid_step": grid_step,
            "truth_s": t1 - t0, "studies_s": t2 - t1,
            "optima": {r.seed: r.optimum for r in rows}}
    return results, info


def main(argv: list[str] | None = None) -> int:
    """Measure and print every target."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--population", type=int, default=50,
                    help="virtual participants for the truth targets (default 50)")
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--studies", type=int, default=20,
                    help="six-participant two-day studies (default 20)")
    ap.add_argument("--grid-step", type=float, default=50.0,
                    help="grid of the true optimum, Nm/rad (default 50)")
    ap.add_argument("--truth-trials", type=int, default=2,
                    help="common-random-number trials per true cost (default 2)")
    ap.add_argument("--jobs", type=int, default=1, help="processes (default 1)")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="a config override, e.g. cost.normalisation=squared")
    ap.add_argument("--markdown", action="store_true", help="print the markdown table")
    ap.add_argument("--optima", action="store_true", help="also print every true optimum")
    ap.add_argument("--json", type=Path, default=None, metavar="PATH",
                    help="also write the results and the run's settings as JSON")
    args = ap.parse_args(argv)
    results, info = measure(args.population, args.first_seed, args.studies, args.overrides,
                            args.grid_step, args.truth_trials, args.jobs)
    print(markdown(results) if args.markdown else text(results), end="")
    if args.json is not None:
        info = {**info, "optima": {str(k): list(v) for k, v in info["optima"].items()}}
        args.json.write_text(json.dumps({"results": [dataclasses.asdict(r) for r in results],
                                         "info": info}, indent=1))
    if args.optima:
        for seed, opt in info["optima"].items():
            print(f"V{seed}: optimum ({opt[0]:.0f}, {opt[1]:.0f})")
    passed = sum(r.passed is True for r in results)
    scored = sum(r.passed is not None for r in results)
    print(f"\n{passed}/{scored} targets pass · population {info['population']}, "
          f"{info['studies']} studies, overrides {info['overrides'] or 'none'} · truth "
          f"{info['truth_s']:.0f} s, studies {info['studies_s']:.0f} s", file=sys.stderr)
    return 0 if passed == scored else 1


if __name__ == "__main__":
    os.environ.setdefault("HYDRA_FULL_ERROR", "0")
    sys.exit(main())
