"""The recommended optimiser: paper CMA-ES trials, a GP surrogate's recommendation (the
seam's contract — snapshots, bad tells, seeds — runs in tests/test_optimizer_contract.py)."""

from __future__ import annotations

import random
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hilo_protocol.optimizer import Optimizer, OptimizerSettings, make_optimizer
from hilo_protocol.optimizer.gp import fit_surrogate, recommend
from hilo_protocol.storage.journal import read_journal
from tests.killing import SoakResult, run_until_done

BOX = (np.zeros(2), np.full(2, 400.0))
SURROGATE = OptimizerSettings(name="surrogate", surrogate_after=2)


def landscape(k: np.ndarray) -> np.ndarray:
    """A smooth positive cost with its minimum at (300, 120)."""
    return 2.0 + ((k[..., 0] - 300.0) / 150.0) ** 2 + ((k[..., 1] - 120.0) / 100.0) ** 2


def noisy_trials(n: int, seed: int, bout_sd: float = 0.0, noise: float = 0.05):
    rng = np.random.default_rng(seed)
    k = rng.uniform(0, 400, (n, 2))
    bout = np.arange(n) // 7
    offsets = rng.normal(0.0, bout_sd, bout.max() + 1)
    cost = landscape(k) * np.exp(rng.normal(0, noise, n) + offsets[bout])
    return k, cost, bout


def test_recommendation_finds_the_minimum_of_a_noisy_landscape() -> None:
    k, cost, bout = noisy_trials(70, seed=1, noise=0.15)
    point, predicted, _ = recommend(fit_surrogate(k, cost, bout, *BOX))
    assert np.linalg.norm(point - [300.0, 120.0]) < 40.0
    assert predicted == pytest.approx(2.0, rel=0.1)
    # the best single (noisy) trial is truly worse than the model's minimum
    assert landscape(point) < landscape(k[np.argmin(cost)])


def test_bout_offsets_are_modelled_not_mistaken_for_stiffness() -> None:
    k, cost, bout = noisy_trials(70, seed=4, bout_sd=0.3, noise=0.03)
    fit = fit_surrogate(k, cost, bout, *BOX)
    assert fit.bout_ratio > 0
    point, _, _ = recommend(fit)
    assert np.linalg.norm(point - [300.0, 120.0]) < 60.0


def test_fit_refuses_bad_input() -> None:
    k, cost, bout = noisy_trials(5, seed=0)
    with pytest.raises(ValueError, match="≥ 3 trials"):
        fit_surrogate(k[:2], cost[:2], bout[:2], *BOX)
    with pytest.raises(ValueError, match="> 0"):
        fit_surrogate(k, -cost, bout, *BOX)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(3, 40))
def test_recommendation_always_lies_in_the_box(seed: int, n: int) -> None:
    k, cost, bout = noisy_trials(n, seed)
    point, predicted, r = recommend(fit_surrogate(k, cost, bout, *BOX))
    assert np.all(point >= 0) and np.all(point <= 400)
    assert predicted > 0 and 0.0 <= r <= 1.0


def run_generations(opt: Optimizer, generations: int, seed: int = 0) -> list[list[tuple]]:
    rng = np.random.default_rng(seed)
    asked = []
    for _ in range(generations):
        cands = opt.ask()
        asked.append([c.applied for c in cands])
        k = np.array([c.applied for c in cands])
        opt.tell(list(landscape(k) * np.exp(rng.normal(0, 0.1, len(k)))))
    return asked


def test_trials_are_the_paper_cmaes_trials_bit_for_bit() -> None:
    ours = make_optimizer(SURROGATE, seed=11)
    paper = make_optimizer(replace(SURROGATE, name="cmaes"), seed=11)
    assert run_generations(ours, 10) == run_generations(paper, 10)
    assert np.array_equal(ours.mean, paper.mean)
    assert not np.array_equal(ours.recommendation, paper.recommendation)


def test_recommendation_is_the_mean_until_enough_bouts_then_the_model() -> None:
    opt = make_optimizer(SURROGATE, seed=3)
    run_generations(opt, 1)
    assert np.array_equal(opt.recommendation, opt.mean)
    assert "too few" in str(opt.status()["model"])
    run_generations(opt, 9, seed=1)
    rec = opt.recommendation
    assert not np.array_equal(rec, opt.mean)
    assert np.linalg.norm(rec - [300, 120]) < np.linalg.norm(np.array([200, 200]) - [300, 120])
    assert opt.status()["model"] == "gp" and opt.status()["predicted_cost"] > 0


QUICK = ["+participant=S1", "protocol=quick", "optimizer=surrogate",
         "optimizer.surrogate_after=1"]


def test_cli_validates_the_recommendation_and_journals_it(cli) -> None:
    run = cli.run(*QUICK, "day=1")
    assert run.returncode == 0, run.stderr
    events = read_journal(cli.participant("S1", "quick") / "journal.jsonl").events
    told = [e for e in events if e["event"] == "generation_told"]
    assert told and all("recommended" in e and e["status"]["model"] == "gp" for e in told)
    validated = [e for e in events if e["event"] == "trial_completed"
                 and e.get("condition") == "last_mean"]
    assert validated
    assert validated[0]["trained_stiffness"] == pytest.approx(told[-1]["recommended"])
    assert told[-1]["recommended"] != told[-1]["mean"]


@pytest.mark.slow
def test_killed_surrogate_study_resumes_to_the_same_trials(cli, tmp_path) -> None:
    reference = type(cli)(tmp_path / "reference")
    reference.cwd.mkdir()
    for day in (1, 2):
        assert reference.run(*QUICK, f"day={day}").returncode == 0
    expected = (reference.participant("S1", "quick") / "trials.csv").read_bytes()
    result = SoakResult()
    rng = random.Random(3)
    for day in (1, 2):
        run_until_done(cli, [*QUICK, f"day={day}"], kills=3, rng=rng, max_delay_s=2.0,
                       result=result)
    assert result.kills >= 3
    assert (cli.participant("S1", "quick") / "trials.csv").read_bytes() == expected


def test_a_joint_that_does_not_matter_gets_the_longer_length_scale() -> None:
    rng = np.random.default_rng(2)
    k = rng.uniform(0, 400, (70, 2))
    cost = (2.0 + ((k[:, 0] - 250.0) / 100.0) ** 2) * np.exp(rng.normal(0, 0.05, 70))
    fit = fit_surrogate(k, cost, np.arange(70) // 7, *BOX)
    hip, knee = fit.lengthscale
    assert knee > hip
    point, _, _ = recommend(fit)
    assert abs(point[0] - 250.0) < 30.0


def test_the_warp_spreads_low_stiffness() -> None:
    from hilo_protocol.optimizer.gp import warp

    z = warp(np.array([[0.0, 100.0], [100.0, 400.0]]), *BOX)
    assert z.tolist() == [[0.0, 0.5], [0.5, 1.0]]
    assert warp(np.array([[-5.0, 500.0]]), *BOX).tolist() == [[0.0, 1.0]]
