"""hilo-rehearse: regret on the true cost, paired tests and validation power."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hilo_protocol.rehearse import power
from hilo_protocol.rehearse.runs import find_runs


def rehearse_command() -> list[str]:
    script = Path(sys.executable).with_name("hilo-rehearse")
    return [str(script)] if script.exists() else [sys.executable, "-m",
                                                 "hilo_protocol.rehearse.cli"]


def rehearse(cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*rehearse_command(), *args], cwd=cwd, capture_output=True,
                          text=True, timeout=600, check=False)


@pytest.fixture(scope="module")
def rehearsal(tmp_path_factory) -> Path:
    """Three participants × two optimisers through the quick two-day protocol."""
    from tests.conftest import CLI

    root = tmp_path_factory.mktemp("rehearsal")
    cli = CLI(root)
    run = cli.run("--multirun", "+participant=S1,S2,S3", "protocol=quick",
                  "optimizer=paper,surrogate", "++optimizer.surrogate_after=1", "day=1",
                  "data_dir=rh/${hydra:runtime.choices.optimizer}")
    assert run.returncode == 0, run.stderr
    run = cli.run("--multirun", "+participant=S1,S2,S3", "protocol=quick",
                  "optimizer=paper,surrogate", "++optimizer.surrogate_after=1", "day=2",
                  "data_dir=rh/${hydra:runtime.choices.optimizer}")
    assert run.returncode == 0, run.stderr
    return root


@pytest.mark.slow
def test_runs_are_found_with_their_optimiser_and_config(rehearsal: Path) -> None:
    runs = find_runs(rehearsal / "rh")
    assert sorted({r.label for r in runs}) == ["cmaes/paper", "surrogate"]
    assert len(runs) == 6 and {r.participant for r in runs} == {"S1", "S2", "S3"}
    for r in runs:
        assert len(r.cost) == 28 and r.recommended(14) is not None
        assert r.recommended(28) is not None and r.recommended(15) is None
    by = {(r.label, r.participant): r for r in runs}
    # same participant, same trials: the surrogate walks the paper's CMA-ES trials
    assert np.array_equal(by["cmaes/paper", "S1"].stiffness, by["surrogate", "S1"].stiffness)


@pytest.mark.slow
def test_report_scores_every_optimiser_on_the_same_participants(rehearsal: Path) -> None:
    out = rehearsal / "report"
    done = rehearse(rehearsal, "rh", "--evaluations", "14", "28", "--participants", "3",
                    "--jobs", "2", "--out", str(out))
    assert done.returncode == 0, done.stderr
    report = json.loads((out / "rehearsal.json").read_text())
    for n in ("14", "28"):
        table = report["regret"][n]
        assert table["participants"] == 3
        assert set(table) == {"participants", "fixed K0", "cmaes/paper · last mean",
                              "cmaes/paper · best observed", "surrogate · recommended",
                              "surrogate · best observed"}
        tests = report["paired_tests"][n]
        assert "surrogate · recommended" not in tests and len(tests) == 4
    with (out / "regret.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * 2 * (1 + 2 + 2)  # participants × evaluations × methods
    assert all(float(r["regret"]) >= 0 for r in rows)
    for r in rows:  # regret is relative to the participant's least known true cost
        assert float(r["regret"]) == pytest.approx(
            (float(r["true_cost"]) - float(r["optimum_cost"])) / float(r["optimum_cost"]))
    assert len({r["optimum_cost"] for r in rows if r["seed"] == rows[0]["seed"]}) == 1
    # the surrogate's best observed trial is the paper's: same trials, same costs
    by = {(r["participant"], r["method"], r["evaluations"]): r for r in rows}
    for p in ("S1", "S2", "S3"):
        a = by[p, "cmaes/paper · best observed", "28"]
        b = by[p, "surrogate · best observed", "28"]
        assert (a["hip"], a["knee"], a["regret"]) == (b["hip"], b["knee"], b["regret"])
    p = report["validation_power"]["cmaes/paper"]
    assert p["design"] == {"participants": 3, "rounds_per_day": 1, "days": 2}
    assert 0.0 <= p["empirical_power"] <= 1.0 and 0.0 <= p["model_power"] <= 1.0
    assert "relative regret after 28 evaluations (3 participants)" in done.stdout
    assert "validation power · surrogate" in done.stdout


@pytest.mark.slow
@pytest.mark.parametrize(("args", "message"), [
    (["nowhere"], "nowhere: no such folder"),
    (["empty"], "no participant folders"),
    (["rh", "--evaluations", "0"], "--evaluations: must be > 0"),
    (["rh", "--evaluations", "700"], "no run reached 700 evaluations"),
    (["rh", "--participants", "1"], "--participants: must be ≥ 2"),
])
def test_user_mistakes_are_one_line(rehearsal: Path, args: list[str], message: str) -> None:
    (rehearsal / "empty").mkdir(exist_ok=True)
    done = rehearse(rehearsal, *args)
    assert done.returncode == 2
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert "Traceback" not in done.stderr


def test_model_power_grows_with_participants_and_rounds() -> None:
    a = power.model_power(-0.5, 0.3, 1.0, 6, 6)
    assert a < power.model_power(-0.5, 0.3, 1.0, 12, 6) < power.model_power(-0.5, 0.3, 1.0, 24, 6)
    assert a < power.model_power(-0.5, 0.3, 1.0, 6, 30)
    assert power.model_power(+0.5, 0.3, 1.0, 30, 6) < 0.01  # the wrong direction
    assert power.model_power(-0.5, 0.0, 0.01, 6, 6) > 0.999


def test_rounds_cannot_average_away_between_participant_scatter() -> None:
    # τ alone gives d = 0.3/1.0: 6 participants never reach 80 % whatever the rounds
    assert power.rounds_needed(-0.3, 1.0, 0.5, participants=6, days=2) is None
    n = power.participants_needed(-0.3, 1.0, 0.5, trials=6)
    assert n is not None and power.model_power(-0.3, 1.0, 0.5, n, 6) >= 0.8
    assert power.model_power(-0.3, 1.0, 0.5, n - 1, 6) < 0.8
    r = power.rounds_needed(-0.5, 0.1, 2.0, participants=6, days=2)
    assert r is not None and r > 1


def test_empirical_power_matches_the_design() -> None:
    rng = np.random.default_rng(0)
    strong = power.Differences([rng.normal(-1.0, 0.2, 6) for _ in range(50)])
    null = power.Differences([rng.normal(0.0, 1.0, 6) for _ in range(50)])
    assert power.empirical_power(strong, 6) > 0.95
    assert power.empirical_power(null, 6) < 0.1
    delta, _tau, sw = strong.components()
    assert delta == pytest.approx(-1.0, abs=0.05) and sw == pytest.approx(0.2, abs=0.05)


def test_validation_differences_pair_conditions_within_a_round() -> None:
    trials = [{"day": d, "round": r, "condition": c, "cost": cost}
              for d, r, c, cost in [(1, 1, "baseline", 3.0), (1, 1, "last_mean", 2.0),
                                    (1, 2, "baseline", 4.0), (1, 2, "last_mean", 3.5),
                                    (2, 1, "baseline", 2.0)]]
    diffs = power.validation_differences([trials])
    assert len(diffs.values) == 1
    assert diffs.values[0].tolist() == [-1.0, -0.5]


@pytest.mark.slow
def test_record_false_writes_no_recording_and_changes_nothing_else(cli) -> None:
    args = ["+participant=S2", "protocol=quick", "day=1"]
    assert cli.run(*args, "data_dir=with").returncode == 0
    run = cli.run(*args, "data_dir=without", "record=false")
    assert run.returncode == 0, run.stderr
    with_rec, without = cli.cwd / "with/quick/S2", cli.cwd / "without/quick/S2"
    assert list((with_rec / "recordings").glob("*.mcap"))
    assert not list(without.rglob("*.mcap")) and not (without / "recordings").exists()
    assert (with_rec / "trials.csv").read_bytes() == (without / "trials.csv").read_bytes()
    assert "(journal.jsonl, trials.csv)" in run.stdout and "recordings/" not in run.stdout
