"""The peer optimisers ``cmaes_noise`` and ``tpe``: their own rules, the CLI.

The seam's contract runs for each peer in tests/test_optimizer_contract.py (the packaged
suite, hilo_protocol.testing.optimizer); here the bounds under many settings, the noise
handler's mapping onto a bout, TPE's recommendation and spread, and one study per peer
through the real CLI, once uninterrupted and once killed mid-day and resumed (identical
``trials.csv``).
"""

from __future__ import annotations

import logging
import math
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hilo_protocol.optimizer import Candidate, Optimizer, OptimizerSettings, make_optimizer
from hilo_protocol.storage.journal import read_journal
from hilo_protocol.testing.optimizer import random_costs, run
from tests.conftest import CLI
from tests.killing import check_study

OPTIMUM = np.array([120.0, 300.0])
MEAN0 = np.array([200.0, 200.0])
REPO = Path(__file__).resolve().parents[1]

#: One configuration per peer, as its shipped config file sets it.
PEERS = {
    "cmaes_noise": OptimizerSettings(name="cmaes_noise", preset="pycma", reevaluations=1),
    "tpe": OptimizerSettings(name="tpe", startup_trials=7),
}
#: More configurations for the contract tests (other presets, more re-evaluations).
VARIANTS = {
    **PEERS,
    "cmaes_noise-paper-r3": OptimizerSettings(name="cmaes_noise", preset="paper", popsize=8,
                                              reevaluations=3),
    "tpe-startup3": OptimizerSettings(name="tpe", startup_trials=3),
}
variant = pytest.mark.parametrize("key", sorted(VARIANTS))
#: The same, TPE's (optuna's sampler: about 12 s each) among the slow tests.
variant_tpe_slow = pytest.mark.parametrize("key", [
    pytest.param(k, marks=pytest.mark.slow) if VARIANTS[k].name == "tpe" else k
    for k in sorted(VARIANTS)])


def noisy_quadratic(rng: np.random.Generator) -> Callable[[Candidate], float]:
    def cost(c: Candidate) -> float:
        return float(np.sum(((np.array(c.applied) - OPTIMUM) / 100.0) ** 2)
                     + 0.1 * rng.normal())
    return cost


# -- the registry, the status --------------------------------------------------------------
@variant
def test_registry_builds_the_peer_around_the_initial_mean(key: str) -> None:
    s = VARIANTS[key]
    opt = make_optimizer(s, 0)
    assert opt.name == s.name
    opt.ask()
    assert np.array_equal(opt.mean, MEAN0)  # the mean does not move before a tell


@variant
def test_recommendation_is_the_mean_and_status_says_what_the_peer_did(key: str) -> None:
    s = VARIANTS[key]
    opt = make_optimizer(s, 3)
    for gen_costs in random_costs(4, 3, s.popsize):
        opt.ask()
        opt.tell(gen_costs)
        assert np.array_equal(opt.recommendation, opt.mean) and opt.status()
    if s.name == "tpe":
        assert opt.status()["best_cost"] == min(map(min, random_costs(4, 3, s.popsize)))
        assert make_optimizer(s, 3).status() == {"model": "random (startup)"}
    else:
        assert opt.status()["sigma_factor"] == opt.last_sigma_factor


PUSHES = {
    "down": lambda a, r: float(np.sum(a)),
    "up": lambda a, r: -float(np.sum(a)),
    "corner": lambda a, r: float(abs(a[0] - 400) + a[1]),
    "random": lambda a, r: float(r),
}


def check_bounds(s: OptimizerSettings, seed: int, push: str, noise: list[float],
                 generations: int) -> None:
    opt = make_optimizer(s, seed)
    lo, hi = np.array(s.lower), np.array(s.upper)
    for g in range(generations):
        population = opt.ask()
        for c in population:
            applied, sampled = np.array(c.applied), np.array(c.sampled)
            assert np.all(lo <= applied) and np.all(applied <= hi)
            assert np.array_equal(applied, np.clip(sampled, lo, hi))
        opt.tell([PUSHES[push](np.array(c.applied), noise[(s.popsize * g + c.index)
                                                           % len(noise)])
                  for c in population])
        assert np.all(lo <= opt.mean) and np.all(opt.mean <= hi)
        assert np.all(np.isfinite(opt.covariance)) and opt.sigma > 0


@settings(max_examples=30, deadline=None)
@given(
    push=st.sampled_from(sorted(PUSHES)),
    preset=st.sampled_from(["paper", "pycma"]),
    reevaluations=st.integers(1, 3),
    seed=st.integers(0, 2**63),
    sigma0=st.floats(1.0, 3000.0),
    mean0=st.tuples(st.floats(0.0, 400.0), st.floats(0.0, 400.0)),
    noise=st.lists(st.floats(-1e3, 1e3), min_size=70, max_size=70),
)
def test_cmaes_noise_applied_stiffness_and_mean_never_leave_the_bounds(
        push: str, preset: str, reevaluations: int, seed: int, sigma0: float,
        mean0: tuple[float, float], noise: list[float]) -> None:
    s = OptimizerSettings(name="cmaes_noise", preset=preset, reevaluations=reevaluations,
                          sigma0=sigma0, mean0=mean0)
    check_bounds(s, seed, push, noise, 10)


@pytest.mark.parametrize("push", sorted(PUSHES))
@pytest.mark.parametrize("seed", [0, 2**63 - 1])
def test_tpe_applied_stiffness_and_mean_never_leave_the_bounds(push: str, seed: int) -> None:
    s = OptimizerSettings(name="tpe", lower=(50.0, 0.0), upper=(300.0, 120.0),
                          mean0=(100.0, 60.0))
    check_bounds(s, seed, push, list(np.random.default_rng(seed).normal(size=70)), 6)
    opt = make_optimizer(s, seed)
    assert all(c.sampled == c.applied for c in opt.ask())  # within the box by construction


def test_importing_the_package_imports_neither_optuna_nor_pycma() -> None:
    code = ("import sys, hilo_protocol.optimizer, hilo_protocol.optimizer._box; "
            "print(sorted({'cma', 'optuna'} & set(sys.modules)))")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO),
                                                         os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                            text=True, check=True, timeout=60)
    assert result.stdout.strip() == "[]"


# -- it optimises ----------------------------------------------------------------------
def final_distances(s: OptimizerSettings, blind: bool) -> np.ndarray:
    """Distance of the mean to the optimum after 10 generations, for 20 seeds."""
    distances = []
    for seed in range(20):
        opt = make_optimizer(s, seed)
        rng = np.random.default_rng(1000 + seed)
        cost = noisy_quadratic(rng)
        for _ in range(10):
            population = opt.ask()
            opt.tell([float(rng.normal()) if blind else cost(c) for c in population])
        distances.append(float(np.linalg.norm(opt.mean - OPTIMUM)))
    return np.array(distances)


def optimised(distances: np.ndarray) -> bool:
    start = float(np.linalg.norm(MEAN0 - OPTIMUM))
    return bool(np.sum(distances < 0.5 * start) >= 18 and np.median(distances) < 0.25 * start)


@variant_tpe_slow
def test_mean_approaches_the_optimum_of_a_noisy_quadratic_in_ten_generations(key: str) -> None:
    s = VARIANTS[key]
    assert optimised(final_distances(s, blind=False))
    # the criterion can fail: with costs that ignore the stiffness it does
    assert not optimised(final_distances(s, blind=True))


# -- cmaes_noise: the noise handler's mapping onto a bout ------------------------------
@pytest.mark.parametrize(("preset", "popsize", "reevaluations"), [
    ("pycma", 7, 1), ("paper", 7, 2), ("pycma", 7, 3), ("paper", 10, 4)])
def test_cmaes_noise_bout_is_new_samples_then_perturbed_reevaluations(
        preset: str, popsize: int, reevaluations: int) -> None:
    from hilo_protocol.optimizer.cmaes_noise import NoiseHandlingCMAESOptimizer
    s = OptimizerSettings(name="cmaes_noise", preset=preset, popsize=popsize,
                          reevaluations=reevaluations)
    lam = popsize - reevaluations
    opt = make_optimizer(s, 4)
    assert isinstance(opt, NoiseHandlingCMAESOptimizer)
    # the new samples are plain CMA-ES's for a population of λ' = popsize − reevaluations
    plain = make_optimizer(OptimizerSettings(preset=preset, popsize=lam), 4)
    assert [c.sampled for c in opt.ask()[:lam]] == [c.sampled for c in plain.ask()]
    assert opt.learning_rates()["weights"] == plain.learning_rates()["weights"]
    rng = np.random.default_rng(0)
    for _ in range(6):
        population = opt.ask()
        assert len(opt._cma.ask()) == lam  # what CMA-ES itself samples and is told
        new, reeval = population[:lam], population[lam:]
        assert len(reeval) == reevaluations
        xs = np.array([c.sampled for c in new])
        std = np.sqrt(np.diag(opt.covariance))
        for k, c in enumerate(reeval):
            # a perturbation of new sample k (pycma: ask(1, x_k, sigma_fac=1e-7))
            step = np.abs(np.array(c.sampled) - xs[k])
            assert np.max(step) > 0 and np.all(step < 1e-7 * 10 * std)
            others = np.delete(xs, k, axis=0)
            assert np.min(np.linalg.norm(others - c.sampled, axis=1)) > 1e-3
        opt.tell(list(rng.normal(size=popsize)))


def test_cmaes_noise_measures_noise_and_raises_sigma_as_pycma_does() -> None:
    """Inside the box (no clipping) the factor and noiseS equal pycma's own handler's.

    For reevaluations = 1 pycma re-evaluates the first solution, as here, so its stock
    ``NoiseHandler``, called the way ``cma.fmin`` calls it, must agree exactly.
    """
    from hilo_protocol.optimizer import _pycma
    wide = {"lower": (-1e9, -1e9), "upper": (1e9, 1e9)}
    for kind in ("noise", "clean"):
        opt = make_optimizer(OptimizerSettings(name="cmaes_noise", preset="pycma", **wide), 5)
        reference = _pycma.cma.NoiseHandler(2, maxevals=1, reevals=1)
        rng = np.random.default_rng(0)
        factors = []
        for _ in range(12):
            population = opt.ask()
            if kind == "noise":
                costs = [float(rng.normal()) for _ in population]
            else:
                costs = [float(np.sum((np.array(c.applied) - OPTIMUM) ** 2)) for c in population]
            sigma = opt.sigma
            x = [np.array(c.sampled) for c in population[:6]]
            again = iter(costs[6:])
            expected = reference(x, costs[:6], lambda _x, it=again: next(it),
                                 lambda _n, xm, _s: [xm])
            opt.tell(costs)
            assert opt.last_sigma_factor == expected
            assert opt.noise_measure == reference.noiseS
            factors.append(opt.last_sigma_factor)
            assert sigma > 0
        alpha = opt.learning_rates()["noise_alphasigma"]
        assert alpha == pytest.approx(1 + 2 / 12)
        if kind == "noise":  # pure noise: the ranking is noise-bound, σ is raised
            assert factors.count(alpha) >= 8 and opt.noise_measure > 0
        else:  # a clean quadratic: no noise seen, σ left to CMA-ES
            assert set(factors) == {1.0} and opt.noise_measure < 0


def test_cmaes_noise_sigma_is_cmaes_sigma_times_the_noise_factor() -> None:
    s = OptimizerSettings(name="cmaes_noise", preset="pycma", sigma0=20.0)
    opt = make_optimizer(s, 8)
    plain = make_optimizer(OptimizerSettings(preset="pycma", popsize=6, sigma0=20.0), 8)
    population, plain_population = opt.ask(), plain.ask()
    costs = [float(v) for v in np.random.default_rng(3).normal(size=7)]
    opt.tell(costs)
    plain.tell(costs[:6])
    assert np.array_equal(opt.mean, plain.mean)
    assert opt.sigma == plain.sigma * opt.last_sigma_factor
    assert [c.sampled for c in population[:6]] == [c.sampled for c in plain_population]


@pytest.mark.parametrize(("field", "value", "match"), [
    ("reevaluations", 0, "optimizer.reevaluations"),
    ("reevaluations", 4, "optimizer.reevaluations"),
    ("preset", "hansen", "optimizer.preset"),
])
def test_cmaes_noise_bad_settings_name_the_field(field: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_optimizer(OptimizerSettings(name="cmaes_noise", **{field: value}), 0)


def test_bad_seeds_are_rejected() -> None:
    for s in PEERS.values():
        for seed in (-1, 1.5, True, "1"):
            with pytest.raises(ValueError, match="seed"):
                make_optimizer(s, seed)  # type: ignore[arg-type]


# -- tpe: recommendation, spread, settings, quiet Optuna ---------------------------------
def test_tpe_mean_is_the_best_observed_and_sigma_the_last_generations_spread() -> None:
    s = PEERS["tpe"]
    opt = make_optimizer(s, 6)
    assert np.array_equal(opt.mean, MEAN0)
    assert np.allclose(opt.covariance, np.diag([400.0**2 / 12] * 2))
    told: list[tuple[float, tuple[float, ...]]] = []
    cost = noisy_quadratic(np.random.default_rng(2))
    for _ in range(4):
        population = opt.ask()
        costs = [cost(c) for c in population]
        opt.tell(costs)
        told += list(zip(costs, (c.applied for c in population), strict=True))
        assert np.array_equal(opt.mean, min(told)[1])
        points = np.array([c.applied for c in population])
        assert np.array_equal(opt.covariance, np.cov(points, rowvar=False))
        assert opt.sigma == math.sqrt(np.mean(np.diag(np.cov(points, rowvar=False))))


def test_tpe_learning_rates_are_the_samplers_settings() -> None:
    from hilo_protocol.optimizer.tpe import TPEOptimizer
    opt = make_optimizer(OptimizerSettings(name="tpe", startup_trials=3), 2**63 - 1)
    assert isinstance(opt, TPEOptimizer)
    lr = opt.learning_rates()
    assert lr["n_startup_trials"] == 3 and lr["multivariate"] and lr["constant_liar"]
    assert 0 <= lr["seed"] < 2**32  # Optuna's RandomState takes 32-bit seeds
    sampler = opt.study.sampler
    assert sampler._n_startup_trials == 3 and sampler._constant_liar
    assert sampler._multivariate is True and sampler._n_ei_candidates == lr["n_ei_candidates"]


def test_tpe_bout_is_a_batch_of_running_trials_under_the_constant_liar() -> None:
    """While a bout is pending its trials are RUNNING (the liar counts them as bad)."""
    import optuna
    opt = make_optimizer(OptimizerSettings(name="tpe", startup_trials=0), 1)
    assert opt.study.sampler._constant_liar
    population = opt.ask()
    states = [t.state for t in opt.study.get_trials(deepcopy=False)]
    assert states == [optuna.trial.TrialState.RUNNING] * 7
    opt.tell([float(c.index) for c in population])
    states = [t.state for t in opt.study.get_trials(deepcopy=False)]
    assert states == [optuna.trial.TrialState.COMPLETE] * 7
    points = np.array([c.applied for c in opt.ask()])
    assert len({tuple(p) for p in points}) == 7


def test_tpe_is_quiet_and_leaves_optunas_verbosity_alone() -> None:
    import optuna

    class Collect(logging.Handler):
        def __init__(self) -> None:
            super().__init__(logging.DEBUG)
            self.records: list[logging.LogRecord] = []

        def emit(self, record: logging.LogRecord) -> None:
            self.records.append(record)

    collect = Collect()
    library = logging.getLogger("optuna")  # Optuna's own root logger (it does not propagate)
    previous = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.INFO)
    library.addHandler(collect)
    try:
        opt = make_optimizer(PEERS["tpe"], 0)
        run(opt, random_costs(0, 3, 7))
        Optimizer.load(opt.save()).ask()
        assert optuna.logging.get_verbosity() == optuna.logging.INFO
        optuna.logging.get_logger("optuna.test").info("a caller's own INFO line")
    finally:
        library.removeHandler(collect)
        optuna.logging.set_verbosity(previous)
    assert [r.getMessage() for r in collect.records] == ["a caller's own INFO line"]


# -- through the engine: the CLI, uninterrupted and killed mid-day ----------------------
SHORT = ["protocol=quick", "protocol.optimisation.trial_s=10", "protocol.optimisation.discard_s=2",
         "protocol.validation.trial_s=10", "protocol.final.trial_s=10"]
CONFIGS = {"cmaes_noise": "pycma_noise", "tpe": "tpe"}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_cli_study_runs_and_resumes_after_kills_to_the_same_table(tmp_path: Path,
                                                                  name: str) -> None:
    args = ["+participant=S1", f"optimizer={CONFIGS[name]}", *SHORT]
    reference = CLI(tmp_path / "reference")
    reference.cwd.mkdir()
    for day in (1, 2):
        done = reference.run(*args, f"day={day}")
        assert done.returncode == 0, done.stderr[-3000:]
        assert "Traceback" not in done.stderr and "Trial 0 finished" not in done.stderr
    folder = reference.participant("S1", "quick")
    assert f"name: {name}\n" in (folder / "sessions" / "d1-session01.yaml").read_text()
    events = read_journal(folder / "journal.jsonl").events
    asked = [e for e in events if e["event"] == "generation_asked"]
    told = [e for e in events if e["event"] == "generation_told"]
    assert [e["generation"] for e in told] == [1, 2, 3, 4]  # 2 bouts a day, 2 days
    scored = []
    for a, t in zip(asked, told, strict=True):
        assert len(a["candidates"]) == len(t["costs"]) == 7
        assert all(0 <= v <= 400 for c in a["candidates"] for v in c["applied"])
        assert t["sigma"] > 0 and np.all(np.isfinite(t["covariance"]))
        assert t["recommended"] == t["mean"] and t["status"]["model"]
        scored += list(zip(t["costs"], (tuple(c["applied"]) for c in a["candidates"]),
                           strict=True))
        if name == "cmaes_noise":  # trial 7 re-evaluates trial 1
            first, last = (np.array(a["candidates"][i]["sampled"]) for i in (0, 6))
            assert 0 < np.max(np.abs(last - first)) < 1e-3
        else:  # tpe: the mean is the best stiffness observed so far
            assert tuple(t["mean"]) == min(scored)[1]
    reference_csv = (folder / "trials.csv").read_bytes()
    assert reference_csv.count(b",optimisation,") == 28

    # killed mid-bout on day 1 (snapshot deleted: the engine replays from the seed), and
    # on day 2 right after a bout was journaled but before its snapshot was written
    cli = CLI(tmp_path / "killed")
    cli.cwd.mkdir()
    killed = cli.participant("S1", "quick")
    crash = cli.run(*args, "day=1", HILO_CRASH_AT="journal.after.trial_completed:11")
    assert crash.returncode == -signal.SIGKILL, crash.stderr[-3000:]
    kinds = [e["event"] for e in read_journal(killed / "journal.jsonl").events]
    assert kinds.count("generation_asked") == 2 and kinds.count("generation_told") == 1
    (killed / "optimizer.state").unlink()
    for day, point in ((1, None), (2, "journal.after.generation_asked:1"), (2, None)):
        env = {"HILO_CRASH_AT": point} if point else {}
        again = cli.run(*args, f"day={day}", **env)
        assert again.returncode == (-signal.SIGKILL if point else 0), again.stderr[-3000:]
    check_study(killed, reference_csv)
