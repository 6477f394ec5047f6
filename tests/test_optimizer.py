"""The optimiser seam and its CMA-ES: snapshots anywhere, learning rates, bounds.

The seam's contract (ask/tell order, bad costs, seeds, the global random states,
snapshots in a fresh process, damaged ones) is the packaged suite's,
hilo_protocol.testing.optimizer, run on every optimiser by tests/test_optimizer_contract.py.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hilo_protocol.optimizer import (
    Candidate,
    Optimizer,
    OptimizerSettings,
    available_optimizers,
    make_optimizer,
)
from hilo_protocol.optimizer.cmaes import CMAESOptimizer
from hilo_protocol.testing.optimizer import random_costs, run, trajectory

OPTIMUM = np.array([120.0, 300.0])
REPO = Path(__file__).resolve().parents[1]


def quadratic(c: Candidate) -> float:
    return float(np.sum((np.array(c.applied) - OPTIMUM) ** 2))


# -- snapshots -------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(
    preset=st.sampled_from(["paper", "pycma"]),
    seed=st.integers(0, 2**63),
    costs=st.lists(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=7, max_size=7),
                   min_size=10, max_size=10),
    stop=st.integers(0, 10),
    point=st.sampled_from(["before_ask", "after_ask", "after_tell"]),
)
def test_save_and_load_anywhere_continues_bit_identically(
        preset: str, seed: int, costs: list[list[float]], stop: int, point: str) -> None:
    s = OptimizerSettings(preset=preset)
    reference = make_optimizer(s, seed)
    run(reference, costs[:stop])
    expected = trajectory(reference, costs, stop)

    opt = make_optimizer(s, seed)
    if point == "after_tell" and stop > 0:
        run(opt, costs[:stop - 1])
        opt.ask()
        opt.tell(costs[stop - 1])  # and save right after this tell
    else:
        run(opt, costs[:stop])
    if point == "after_ask":
        opt.ask()
    restored = Optimizer.load(Optimizer.load(opt.save()).save())  # twice, for good measure
    assert isinstance(restored, CMAESOptimizer)
    assert (restored.generation, restored.pending) == (stop, point == "after_ask")
    assert restored.learning_rates() == opt.learning_rates()
    assert trajectory(restored, costs, stop) == expected


def test_importing_the_package_does_not_import_pycma() -> None:
    code = "import sys, hilo_protocol.optimizer; print('cma' in sys.modules)"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO),
                                                         os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                            text=True, check=True, timeout=60)
    assert result.stdout.strip() == "False"


@pytest.mark.parametrize("data", [b"", b"garbage", b"HILO-OPTIMIZER 99 cmaes\n",
                                  b"HILO-OPTIMIZER 1 cmaes\nnot a pickle",
                                  b"HILO-OPTIMIZER 1 nelder-mead\n"])
def test_load_rejects_what_is_not_a_snapshot(data: bytes) -> None:
    with pytest.raises(ValueError):
        Optimizer.load(data)


# -- learning rates --------------------------------------------------------------------
def assert_rates_equal(actual: dict, expected: dict, rel: float = 1e-12) -> None:
    assert set(actual) == set(expected)
    for key, value in expected.items():
        assert actual[key] == pytest.approx(value, rel=rel), key


def tutorial(n: int, lam: int) -> dict[str, float | list[float]]:
    """Hansen's tutorial defaults, written out independently of the implementation."""
    mu = lam // 2
    w = np.array([math.log(mu + 0.5) - math.log(i + 1) for i in range(mu)])
    w /= w.sum()
    mueff = 1 / float(np.sum(w**2))
    c1 = 2 / ((n + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
    cs = (mueff + 2) / (n + mueff + 5)
    return {"weights": list(w), "mueff": mueff, "c1": c1, "cmu": cmu,
            "cc": (4 + mueff / n) / (n + 4 + 2 * mueff / n), "cs": cs,
            "damps": 1 + 2 * max(0, math.sqrt((mueff - 1) / (n + 1)) - 1) + cs, "c_mean": 1.0}


PAPER_TABLE = {"mueff": 2.0286, "c1": 0.1548, "cmu": 0.0579, "cc": 0.6246, "cs": 0.4462,
               "damps": 1.4462}


def test_paper_preset_has_the_papers_learning_rates_in_pycma() -> None:
    opt = make_optimizer(OptimizerSettings(), 0)
    assert isinstance(opt, CMAESOptimizer)
    lr = opt.learning_rates()
    assert set(lr) == {"weights", "mueff", "c1", "cmu", "cc", "cs", "damps", "c_mean"}
    for key, value in PAPER_TABLE.items():
        assert lr[key] == pytest.approx(value, abs=1e-4), key
    raw = np.log(3.5) - np.log([1.0, 2.0, 3.0])
    assert lr["weights"] == pytest.approx(list(raw / raw.sum()), abs=1e-12)
    assert_rates_equal(lr, tutorial(2, 7))
    # what pycma itself records agrees, and no weight is negative (no active CMA)
    es = opt._es
    assert es.sp.weights.mu == 3 and es.sp.popsize == 7
    assert min(es.sp.weights) == 0.0 and not es.opts["CMA_active"]
    assert es.sp.weights.mueff == pytest.approx(tutorial(2, 7)["mueff"], rel=1e-12)
    assert es.sp.c1 == pytest.approx(PAPER_TABLE["c1"], abs=1e-4)
    assert es.sp.cmu == pytest.approx(PAPER_TABLE["cmu"], abs=1e-4)
    assert es.sp.cc == pytest.approx(PAPER_TABLE["cc"], abs=1e-4)
    assert es.adapt_sigma.cs == pytest.approx(PAPER_TABLE["cs"], abs=1e-4)
    assert es.adapt_sigma.damps * es.opts["CSA_dampfac"] == pytest.approx(
        PAPER_TABLE["damps"], abs=1e-4)
    assert es.sp.lam_mirr == 0
    run(opt, random_costs(3, 3, 7))  # pycma finalises weights on the first tell
    assert opt.learning_rates() == lr and min(es.sp.weights) == 0.0


def test_paper_preset_update_is_the_tutorials_equations() -> None:
    """Replay the paper's Eqs. (2)-(9) by hand on pycma's samples and compare its state."""
    opt = make_optimizer(OptimizerSettings(sigma0=40.0), 11)  # samples stay inside the box
    assert isinstance(opt, CMAESOptimizer)
    lr = opt.learning_rates()
    w, mueff = np.array(lr["weights"]), float(lr["mueff"])
    c1, cmu, cc, cs, ds = (float(lr[k]) for k in ("c1", "cmu", "cc", "cs", "damps"))
    n, mu, chi = 2, 3, math.sqrt(math.pi / 2)  # E‖N(0, I)‖ for n = 2
    m, sigma = np.array([200.0, 200.0]), 40.0
    c = np.array(opt._es.sm.C)  # pycma's C0: I with a 1e-4 eigenvalue spread
    ps, pc = np.zeros(n), np.zeros(n)
    for g in range(1, 6):
        population = opt.ask()
        x = np.array([cand.sampled for cand in population])
        assert np.array_equal(x, [cand.applied for cand in population])
        f = np.sum((x - OPTIMUM) ** 2, axis=1)
        opt.tell(list(f))
        y = (x[np.argsort(f)[:mu]] - m) / sigma
        yw = w @ y
        evals, evecs = np.linalg.eigh(c)
        c_inv_sqrt = evecs @ np.diag(evals**-0.5) @ evecs.T
        m = m + sigma * yw  # c_m = 1
        ps = (1 - cs) * ps + math.sqrt(cs * (2 - cs) * mueff) * c_inv_sqrt @ yw
        hsig = (np.linalg.norm(ps) / math.sqrt(1 - (1 - cs) ** (2 * g))
                < (1.4 + 2 / (n + 1)) * chi)
        pc = (1 - cc) * pc + hsig * math.sqrt(cc * (2 - cc) * mueff) * yw
        delta = (1 - hsig) * cc * (2 - cc)
        c = ((1 + c1 * delta - c1 - cmu * w.sum()) * c + c1 * np.outer(pc, pc)
             + cmu * sum(wi * np.outer(yi, yi) for wi, yi in zip(w, y, strict=True)))
        sigma *= math.exp(cs / ds * (np.linalg.norm(ps) / chi - 1))
        assert opt.mean == pytest.approx(m, rel=1e-9)
        assert opt.sigma == pytest.approx(sigma, rel=1e-9)
        assert opt.covariance == pytest.approx(sigma**2 * c, rel=1e-9)


@pytest.mark.parametrize(("n", "lam"), [(1, 5), (2, 4), (2, 10), (3, 3), (5, 12), (10, 20)])
def test_paper_preset_follows_the_tutorial_formulas_for_other_sizes(n: int, lam: int) -> None:
    s = OptimizerSettings(popsize=lam, mean0=(1.0,) * n, lower=(0.0,) * n, upper=(2.0,) * n,
                          sigma0=0.5)
    assert_rates_equal(make_optimizer(s, 0).learning_rates(), tutorial(n, lam))


def test_pycma_preset_keeps_pycmas_own_defaults() -> None:
    opt = make_optimizer(OptimizerSettings(preset="pycma"), 0)
    assert isinstance(opt, CMAESOptimizer)
    lr, paper = opt.learning_rates(), tutorial(2, 7)
    assert lr["cmu"] == pytest.approx(0.1039, abs=1e-4)
    assert lr["cs"] == pytest.approx(0.5) and lr["damps"] == pytest.approx(1.5)
    raw = np.log(4.0) - np.log([1.0, 2.0, 3.0])  # ln((λ+1)/2) − ln i
    assert lr["weights"] == pytest.approx(list(raw / raw.sum()), abs=1e-12)
    for key in ("mueff", "c1", "cmu", "cc", "cs", "damps"):
        assert lr[key] != pytest.approx(paper[key], abs=1e-3), key
    assert opt._es.opts["CMA_active"] and min(opt._es.sp.weights) < 0  # active CMA


def test_c_mean_reaches_pycma() -> None:
    assert make_optimizer(OptimizerSettings(c_mean=0.5), 0).learning_rates()["c_mean"] == 0.5


# -- bounds ----------------------------------------------------------------------------
PUSHES = {
    "down": lambda a, r: float(np.sum(a)),
    "up": lambda a, r: -float(np.sum(a)),
    "corner": lambda a, r: float(abs(a[0] - 400) + a[1]),
    "random": lambda a, r: float(r),
}


@settings(max_examples=40, deadline=None)
@given(
    push=st.sampled_from(sorted(PUSHES)),
    preset=st.sampled_from(["paper", "pycma"]),
    seed=st.integers(0, 2**32),
    sigma0=st.floats(1.0, 3000.0),
    mean0=st.tuples(st.floats(0.0, 400.0), st.floats(0.0, 400.0)),
    noise=st.lists(st.floats(-1e3, 1e3), min_size=70, max_size=70),
)
def test_applied_stiffness_and_mean_never_leave_the_bounds(
        push: str, preset: str, seed: int, sigma0: float, mean0: tuple[float, float],
        noise: list[float]) -> None:
    s = OptimizerSettings(preset=preset, sigma0=sigma0, mean0=mean0)
    opt = make_optimizer(s, seed)
    lo, hi = np.array(s.lower), np.array(s.upper)
    for g in range(10):
        population = opt.ask()
        assert [c.index for c in population] == list(range(7))
        assert all(c.generation == g + 1 for c in population)
        for c in population:
            applied, sampled = np.array(c.applied), np.array(c.sampled)
            assert np.all(lo <= applied) and np.all(applied <= hi)
            assert np.array_equal(applied, np.clip(sampled, lo, hi))
        opt.tell([PUSHES[push](np.array(c.applied), noise[7 * g + c.index])
                  for c in population])
        assert np.all(lo <= opt.mean) and np.all(opt.mean <= hi)
        assert np.all(np.isfinite(opt.covariance)) and opt.sigma > 0


def test_distribution_does_not_drift_away_from_an_optimum_on_the_bound() -> None:
    opt = make_optimizer(OptimizerSettings(), 0)
    for _ in range(30):
        population = opt.ask()
        opt.tell([sum(c.applied) for c in population])  # best at (0, 0)
    assert np.all(np.abs(opt._es.mean) < 5.0) and opt.sigma < 30.0


def test_feasible_population_is_told_its_costs_unchanged() -> None:
    opt = make_optimizer(OptimizerSettings(sigma0=1.0), 0)
    population = opt.ask()
    costs = [float(i) for i in range(7)]
    assert all(c.sampled == c.applied for c in population)
    assert np.array_equal(opt._ranking_values(np.array(costs)), costs)


# -- the ask/tell protocol -------------------------------------------------------------
def test_initial_state_is_the_settings() -> None:
    opt = make_optimizer(OptimizerSettings(), 0)
    assert (opt.generation, opt.pending) == (0, False)
    assert np.array_equal(opt.mean, [200.0, 200.0]) and opt.sigma == 150.0
    # pycma's C0 is I up to a 1e-4 spread that keeps its eigenvalues distinct
    assert np.allclose(opt.covariance, 150.0**2 * np.eye(2), rtol=1e-4, atol=0)


def test_mean_approaches_the_optimum_of_a_quadratic_within_ten_generations() -> None:
    start = float(np.linalg.norm(np.array([200.0, 200.0]) - OPTIMUM))
    distances = []
    for seed in range(20):
        opt = make_optimizer(OptimizerSettings(), seed)
        for _ in range(10):
            population = opt.ask()
            opt.tell([quadratic(c) for c in population])
        distances.append(float(np.linalg.norm(opt.mean - OPTIMUM)))
    assert max(distances) < 0.5 * start
    assert float(np.median(distances)) < 0.15 * start


# -- registry and settings -------------------------------------------------------------
def test_registry_lists_every_optimiser_and_rejects_unknown_names() -> None:
    assert available_optimizers() == ["cmaes", "cmaes_noise", "surrogate", "tpe"]
    with pytest.raises(ValueError, match="cmaes"):
        make_optimizer(OptimizerSettings(name="bayesopt"), 0)


def test_unknown_preset_and_bad_seed_are_rejected() -> None:
    with pytest.raises(ValueError, match="paper, pycma"):
        make_optimizer(OptimizerSettings(preset="hansen"), 0)
    for seed in (-1, 1.5, True, "1"):
        with pytest.raises(ValueError, match="seed"):
            make_optimizer(OptimizerSettings(), seed)  # type: ignore[arg-type]


@pytest.mark.parametrize(("field", "value"), [
    ("popsize", 1), ("popsize", 7.0), ("sigma0", 0.0), ("sigma0", math.inf), ("c_mean", 0.0),
    ("c_mean", 1.5), ("mean0", (500.0, 200.0)), ("lower", (400.0, 0.0)),
    ("upper", (400.0,)), ("mean0", ()), ("lower", (math.nan, 0.0)), ("mean0", "ab"),
    ("sigma0", "150"), ("c_mean", None),
])
def test_bad_settings_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field if field != "upper" else "length"):
        OptimizerSettings(**{field: value})  # type: ignore[arg-type]


def test_settings_accept_lists_from_the_config() -> None:
    s = OptimizerSettings(mean0=[100, 300], lower=[0, 0], upper=[400, 400])  # type: ignore[arg-type]
    assert s.mean0 == (100.0, 300.0) and s.dimension == 2
    assert make_optimizer(s, 0).ask()[0].generation == 1


def test_the_optimizer_config_and_the_optimizer_settings_declare_the_same_keys() -> None:
    """A setting is one field of each, with the same default; the session copies every
    one by name, so a new setting reaches the optimiser with no copier to edit."""
    import dataclasses

    from hilo_protocol.config.schema import AppConfig, OptimizerConfig
    from hilo_protocol.engine.session import optimizer_settings
    from hilo_protocol.optimizer.base import OptimizerSettings

    config, settings = OptimizerConfig(), OptimizerSettings()
    names = [f.name for f in dataclasses.fields(OptimizerConfig)]
    assert names == [f.name for f in dataclasses.fields(OptimizerSettings)]
    for name in names:
        expected = getattr(config, name)
        assert getattr(settings, name) == (tuple(expected) if isinstance(expected, list)
                                           else expected), name
    app = AppConfig.__new__(AppConfig)
    app.optimizer = dataclasses.replace(config, name="surrogate", surrogate_after=5,
                                        mean0=[100.0, 300.0])
    copied = optimizer_settings(app)
    assert (copied.name, copied.surrogate_after, copied.mean0) == ("surrogate", 5,
                                                                  (100.0, 300.0))
