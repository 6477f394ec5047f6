"""``hilo-analyse``: statistics checked against independent computations, the loading of
a real (engine-written) study folder, the figures' elements, the report and the CLI."""

from __future__ import annotations

import csv
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hydra import compose, initialize_config_dir
from matplotlib.container import ErrorbarContainer
from matplotlib.patches import Ellipse, FancyArrowPatch
from scipy import stats as sps

from hilo_protocol import drivers
from hilo_protocol.analysis import cli, figures, noise, stats, validation_figures
from hilo_protocol.analysis.loading import load_study
from hilo_protocol.analysis.run import analyse
from hilo_protocol.config.load import register_shipped_groups, validate
from hilo_protocol.config.schema import AppConfig
from hilo_protocol.engine.session import run_session
from hilo_protocol.errors import UserError
from hilo_protocol.resources import conf_dir


# -- data sets with known results -------------------------------------------------------
def exact_one_way() -> pd.DataFrame:
    """y = subject + controller + e with Σ rows e = Σ columns e = 0: SS_controller = 8,
    SS_error = 8, so F = (8/2)/(8/6) = 3 exactly, df (2, 6)."""
    subject = [10.0, 20.0, 30.0, 40.0]
    effect = {"baseline": -1.0, "best": 0.0, "last_mean": 1.0}
    e = [[1, -1, 0], [-1, 1, 0], [1, -1, 0], [-1, 1, 0]]
    return pd.DataFrame([{"participant": f"P{i}", "controller": c,
                          "cost": subject[i] + effect[c] + e[i][j]}
                         for i in range(4) for j, c in enumerate(effect)])


def random_two_way(seed: int = 7, n: int = 8, violate: bool = False) -> pd.DataFrame:
    """A seeded controller × day data set. ``violate``: the noise of 'best' grows with
    the participant's index, which breaks sphericity."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        person = rng.normal(5, 2)
        for day in (1, 2):
            for c, shift in (("baseline", 0.0), ("best", -0.6), ("last_mean", -0.4)):
                scale = 4.0 * (i + 1) if violate and c == "best" else 1.0
                rows.append({"participant": f"P{i}", "day": day, "controller": c,
                             "cost": person + shift - 0.3 * day + scale * rng.normal(0, 0.5)})
    return pd.DataFrame(rows)


def helmert(k: int) -> np.ndarray:
    """Orthonormal contrasts, k × (k − 1)."""
    c = np.zeros((k, k - 1))
    for j in range(1, k):
        c[:j, j - 1] = 1.0
        c[j, j - 1] = -j
        c[:, j - 1] /= np.linalg.norm(c[:, j - 1])
    return c


def mauchly(wide: np.ndarray) -> tuple[float, float, float]:
    """Mauchly's W, its chi-square p-value and the Greenhouse–Geisser epsilon, from the
    textbook formulas on orthonormal contrasts (independent of pingouin)."""
    n, k = wide.shape
    s = np.cov(wide @ helmert(k), rowvar=False)
    p = k - 1
    w = np.linalg.det(s) / (np.trace(s) / p) ** p
    chi2 = -(n - 1 - (2 * p * p + p + 2) / (6 * p)) * np.log(w)
    dof = p * (p + 1) / 2 - 1
    eps = np.trace(s) ** 2 / (p * np.trace(s @ s))
    return float(w), float(sps.chi2.sf(chi2, dof)), float(eps)


# -- the statistics ---------------------------------------------------------------------
def test_one_way_f_of_a_constructed_data_set_is_exactly_three() -> None:
    (effect,) = stats.one_way_anova(exact_one_way())
    assert (effect.df1, effect.df2) == (2, 6)
    assert pytest.approx(3.0, rel=1e-12) == effect.F
    assert effect.p_unc == pytest.approx(sps.f.sf(3.0, 2, 6), rel=1e-10)
    assert effect.np2 == pytest.approx(8 / (8 + 8))


def test_two_way_matches_statsmodels_anovarm() -> None:
    from statsmodels.stats.anova import AnovaRM

    data = random_two_way()
    ours = {e.effect: e for e in stats.two_way_anova(data)}
    ref = AnovaRM(data, "cost", "participant", within=["controller", "day"]).fit().anova_table
    for theirs, mine in (("controller", "controller"), ("day", "day"),
                         ("controller:day", "controller × day")):
        e = ours[mine]
        assert pytest.approx(ref.loc[theirs, "F Value"], rel=1e-9) == e.F
        assert (e.df1, e.df2) == (ref.loc[theirs, "Num DF"], ref.loc[theirs, "Den DF"])
        assert e.p_unc == pytest.approx(ref.loc[theirs, "Pr > F"], rel=1e-8)


def test_one_way_on_day_means_equals_statsmodels_and_the_two_way_main_effect() -> None:
    from statsmodels.stats.anova import AnovaRM

    data = random_two_way()
    means = data.groupby(["participant", "controller"], as_index=False)["cost"].mean()
    (one,) = stats.one_way_anova(means)
    ref = AnovaRM(means, "cost", "participant", within=["controller"]).fit().anova_table
    assert pytest.approx(ref.loc["controller", "F Value"], rel=1e-9) == one.F
    assert one.p_unc == pytest.approx(ref.loc["controller", "Pr > F"], rel=1e-8)
    two = {e.effect: e for e in stats.two_way_anova(data)}
    assert pytest.approx(two["controller"].F, rel=1e-9) == one.F


def test_mauchly_and_greenhouse_geisser_match_the_textbook_formulas() -> None:
    data = random_two_way(seed=3, violate=True)
    means = data.groupby(["participant", "controller"], as_index=False)["cost"].mean()
    wide = means.pivot(index="participant", columns="controller", values="cost")
    w, p, eps = mauchly(wide[list(stats.CONTROLLERS)].to_numpy())
    (one,) = stats.one_way_anova(means)
    assert one.mauchly_w == pytest.approx(w, rel=1e-9)
    assert one.mauchly_p == pytest.approx(p, rel=1e-6)
    assert one.eps_gg == pytest.approx(eps, rel=1e-9)
    assert p < stats.ALPHA and one.corrected  # the data set violates sphericity
    assert one.p == pytest.approx(sps.f.sf(one.F, 2 * eps, 2 * (len(wide) - 1) * eps))
    assert (one.df1_used, one.df2_used) == pytest.approx((2 * eps, 2 * (len(wide) - 1) * eps))


def test_interaction_epsilon_uses_kronecker_contrasts() -> None:
    data = random_two_way(seed=11)
    wide = data.pivot_table(index="participant", columns=["controller", "day"],
                            values="cost")[[(c, d) for c in stats.CONTROLLERS for d in (1, 2)]]
    contrasts = np.kron(helmert(3), helmert(2))
    s = np.cov(wide.to_numpy() @ contrasts, rowvar=False)
    eps = np.trace(s) ** 2 / (2 * np.trace(s @ s))
    inter = {e.effect: e for e in stats.two_way_anova(data)}["controller × day"]
    assert inter.eps_gg == pytest.approx(eps, rel=1e-9)
    assert {e.effect: e for e in stats.two_way_anova(data)}["day"].mauchly_w is None


def test_shapiro_on_the_residuals_of_the_additive_model_matches_statsmodels_ols() -> None:
    import statsmodels.formula.api as smf

    data = random_two_way(seed=5)
    fit = smf.ols("cost ~ C(participant) + C(controller) * C(day)", data=data).fit()
    ours = stats.residuals(data, ["controller", "day"])
    np.testing.assert_allclose(ours, fit.resid.to_numpy(), atol=1e-10)
    result = stats.residual_normality("two-way", data, ["controller", "day"])
    ref = sps.shapiro(fit.resid.to_numpy())
    assert (result.W, result.p) == pytest.approx((ref.statistic, ref.pvalue), rel=1e-6)


def test_posthoc_is_paired_t_tests_with_bonferroni() -> None:
    data = random_two_way(seed=9)
    design = stats.design(data.rename(columns={"controller": "condition"}).assign(
        sd=0.0, n=1))
    table = stats.posthoc(design)
    family = table[table["family"] == "controllers (mean over days)"]
    means = design.one_way.pivot(index="participant", columns="controller", values="cost")
    assert len(family) == 3
    for _, row in family.iterrows():
        t, p = sps.ttest_rel(means[row["a"]], means[row["b"]])
        assert row["t"] == pytest.approx(t, rel=1e-9)
        assert row["p_unc"] == pytest.approx(p, rel=1e-9)
        assert row["p_bonf"] == pytest.approx(min(1.0, 3 * p), rel=1e-9)
        diff = means[row["a"]] - means[row["b"]]
        assert row["cohen_dz"] == pytest.approx(diff.mean() / diff.std(ddof=1), rel=1e-6)
    per_day = table[table["family"] == "days, per controller"]
    assert sorted(per_day["at"]) == sorted(stats.CONTROLLERS)


def test_noise_pools_round_variances_and_scales_the_difference_se() -> None:
    rounds = {"baseline": [4.0, 5.0, 6.0], "best": [2.0, 3.0, 4.0], "last_mean": [3.0, 3.0, 3.0]}
    validation = pd.DataFrame([{"participant": "P1", "day": 1, "round": r + 1,
                                "condition": c, "cost": v}
                               for c, vals in rounds.items() for r, v in enumerate(vals)])
    table = noise.noise(stats.validation_units(validation))
    row = table.iloc[0]
    pooled = np.sqrt((1.0 * 2 + 1.0 * 2 + 0.0 * 2) / 6)  # variances 1, 1, 0 with 2 dof each
    assert row["sd_within"] == pytest.approx(pooled)
    assert row["diff_best-baseline"] == pytest.approx(-2.0)
    assert row["se_best-baseline"] == pytest.approx(pooled * np.sqrt(2 / 3))
    assert row["z_best-baseline"] == pytest.approx(-2.0 / (pooled * np.sqrt(2 / 3)))


def test_design_reduces_to_one_day_and_refuses_too_few_participants() -> None:
    data = random_two_way(n=4).rename(columns={"controller": "condition"}).assign(sd=0, n=1)
    one_day = stats.design(data[data["day"] == 1])
    assert one_day.two_way is None and one_day.one_way is not None and one_day.days == [1]
    assert any("only day 1" in r for r in one_day.reasons)
    two = stats.design(data[data["participant"].isin(["P0", "P1"])])
    assert not two.runnable and "fewer than 3 participants" in " ".join(two.reasons)


# -- a real study folder written by the engine on the fake device -----------------------
def _app(data: Path, participant: str, day: int) -> AppConfig:
    register_shipped_groups()
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose("config", overrides=[
            f"+participant={participant}", "protocol=quick", "device.driver=fake",
            "protocol.validation.rounds=2", f"data_dir={data}", f"day={day}"])
    return validate(cfg, [])


def _run_study(data: Path, participants: list[str], days: list[int]) -> Path:
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(drivers.BUILTIN_DRIVERS, "fake", "tests.fakes:FakeExoskeleton")
        for p in participants:
            for d in days:
                assert run_session(_app(data, p, d)) == 0
    return data / "quick"


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three participants, both days of the quick protocol with two validation rounds."""
    return _run_study(tmp_path_factory.mktemp("study"), ["S1", "S2", "S3"], [1, 2])


@pytest.fixture
def study_copy(study_dir: Path, tmp_path: Path) -> Iterator[Path]:
    """A copy of the study to alter."""
    copy = tmp_path / "quick"
    shutil.copytree(study_dir, copy)
    yield copy


def test_loading_reads_journal_trials_and_recordings(study_dir: Path) -> None:
    study = load_study(study_dir)
    assert [p.id for p in study.participants] == ["S1", "S2", "S3"]
    p = study.participants[0]
    assert [g.number for g in p.generations] == [1, 2, 3, 4]
    means, covs = p.mean_path()
    assert means.shape == (5, 2) and covs.shape == (5, 2, 2)
    np.testing.assert_allclose(means[0], [200, 200])
    np.testing.assert_allclose(covs[0], 150.0 ** 2 * np.eye(2))
    assert means[-1].tolist() == p.day_results[2]["last_mean"]
    assert p.timing == "recordings" and p.trials["t_day_min"].notna().all()
    assert (p.trials.groupby("day")["t_day_min"].diff().dropna() > 0).all()
    val = study.validation()
    assert len(val) == 3 * 2 * 2 * 4  # participants × days × rounds × conditions


def test_loading_rebuilds_a_missing_table_and_plots_by_order_without_recordings(
        study_copy: Path) -> None:
    (study_copy / "S1" / "trials.csv").unlink()
    shutil.rmtree(study_copy / "S2" / "recordings")
    study = load_study(study_copy)
    s1, s2 = study.participants[:2]
    assert any("rebuilt" in n for n in s1.notes) and len(s1.trials) == len(s2.trials)
    assert s2.timing == "trial order" and any("no recordings" in n for n in s2.notes)


def test_convergence_figure_has_every_element(study_dir: Path) -> None:
    p = load_study(study_dir).participants[0]
    fig = figures.convergence_figure(p)
    ax = fig.axes[0]
    ellipses = [a for a in ax.patches if isinstance(a, Ellipse)]
    arrows = [a for a in ax.patches if isinstance(a, FancyArrowPatch)]
    assert [e.get_gid() for e in ellipses] == [f"ellipse-G{k}" for k in range(1, 6)]
    assert [a.get_gid() for a in arrows] == [f"step-G{k}" for k in range(1, 5)]
    samples = {c.get_gid(): c for c in ax.collections if (c.get_gid() or "").startswith("s")}
    assert sorted(samples) == [f"samples-g{k}" for k in range(1, 5)]
    assert all(len(c.get_offsets()) == 7 for c in samples.values())
    np.testing.assert_allclose(samples["samples-g1"].get_offsets(), p.generations[0].sampled)
    assert any(c.get_gid() == "best" for c in ax.collections)
    np.testing.assert_allclose(ellipses[0].center, [200, 200])
    assert ellipses[0].width == pytest.approx(300) and ellipses[0].height == pytest.approx(300)
    assert {t.get_text() for t in ax.texts} >= {"G1", "G5"}
    assert ax.get_xlabel().startswith("hip") and ax.get_ylabel().startswith("knee")


def test_cost_and_validation_figures_have_every_element(study_dir: Path) -> None:
    result = analyse(load_study(study_dir))
    p = result.study.participants[0]
    ax = figures.costs_figure(p).axes[0]
    gids = {c.get_gid() for c in ax.collections}
    assert {f"cost-g{k}" for k in range(1, 5)} <= gids
    assert {f"cost-validation-{c}" for c in ("baseline", "best", "last_mean",
                                             "no_assistance")} <= gids
    plotted = sum(len(c.get_offsets()) for c in ax.collections
                  if (c.get_gid() or "").startswith("cost-"))
    assert plotted == len(p.trials)
    units = result.figure_units()
    ax = validation_figures.by_day(units, result.posthoc, result.two_way).axes[0]
    bars = {b.get_gid(): b for b in ax.patches if (b.get_gid() or "").startswith("bar-")}
    assert len(bars) == 4 * 2
    mean = units[(units["condition"] == "best") & (units["day"] == 2)]["cost"].mean()
    assert bars["bar-best-2"].get_height() == pytest.approx(mean)
    errorbars = {c.get_label(): c for c in ax.containers if isinstance(c, ErrorbarContainer)}
    assert set(errorbars) == {f"_errorbar-{c}-{d}" for c in ("baseline", "best", "last_mean",
                                                              "no_assistance") for d in (1, 2)}
    sd = units[(units["condition"] == "best") & (units["day"] == 2)]["cost"].std(ddof=1)
    segments = errorbars["_errorbar-best-2"].lines[2][0].get_segments()[0]
    assert segments[1][1] - segments[0][1] == pytest.approx(2 * sd)
    ax = validation_figures.combined(units, result.posthoc, result.one_way).axes[0]
    assert len([b for b in ax.patches if (b.get_gid() or "").startswith("bar-")]) == 4
    assert "one-way" in ax.figure.get_suptitle()
    fig = validation_figures.per_participant(result.study.validation(), result.units,
                                             result.noise)
    assert len([a for a in fig.axes if a.get_visible()]) == 3


@pytest.mark.slow
def test_cli_writes_the_report_folder(study_dir: Path, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "report"
    assert cli.run([str(study_dir), "--out", str(out)]) == 0
    report = (out / "report.md").read_text()
    for heading in ("Two-way repeated-measures ANOVA", "One-way repeated-measures ANOVA",
                    "Shapiro–Wilk", "Post-hoc", "Noise", "Mauchly"):
        assert heading in report
    for name in ("trials", "generations", "optimisation", "validation_trials",
                 "validation_units", "anova", "normality", "posthoc", "noise", "power"):
        assert (out / f"{name}.csv").is_file()
    for stem in ("convergence", "convergence_S1", "costs", "validation_by_day",
                 "validation_combined", "validation_participants"):
        for ext in ("png", "pdf"):
            assert (out / "figures" / f"{stem}.{ext}").stat().st_size > 1000
    with open(out / "anova.csv") as fh:
        anova = list(csv.DictReader(fh))
    assert [r["effect"] for r in anova] == ["controller", "day", "controller × day",
                                            "controller"]
    units = pd.read_csv(out / "validation_units.csv")
    assert (units["n"] == 2).all() and len(units) == 3 * 2 * 4
    assert "two-way controller: F(2, 4)" in capsys.readouterr().out


@pytest.mark.slow
def test_one_participant_gets_a_reduced_report(study_dir: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.run([str(study_dir / "S1"), "--out", str(tmp_path / "r")]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "reduced report" in err
    report = (tmp_path / "r" / "report.md").read_text()
    assert "The ANOVAs were not run" in report
    assert (tmp_path / "r" / "figures" / "convergence_S1.png").is_file()


@pytest.mark.slow
def test_day_one_only_runs_the_one_way_anova(tmp_path: Path) -> None:
    study = _run_study(tmp_path / "data", ["S1", "S2", "S3"], [1])
    result = analyse(load_study(study))
    assert result.two_way == [] and [e.effect for e in result.one_way] == ["controller"]
    assert result.design.days == [1]
    assert cli.run([str(study), "--out", str(tmp_path / "r")]) == 0
    assert "day 1" in (tmp_path / "r" / "report.md").read_text()


@pytest.mark.parametrize("make", ["missing", "empty", "file"])
def test_a_bad_folder_is_one_line_and_exit_2(tmp_path: Path, make: str,
                                             monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "nowhere"
    if make == "empty":
        target.mkdir()
    elif make == "file":
        target.write_text("x")
    monkeypatch.setattr(sys, "argv", ["hilo-analyse", str(target)])
    with pytest.raises(SystemExit) as stop:
        cli.main()
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("hilo-analyse: error:") and err.count("\n") == 1
    with pytest.raises(UserError):
        load_study(target)


def test_unknown_participant_is_a_user_error(study_dir: Path) -> None:
    with pytest.raises(UserError, match="S9"):
        load_study(study_dir, ["S1", "S9"])


# -- the documented six-participant study (slow: about two minutes) ---------------------
@pytest.mark.slow
def test_six_participant_simulated_study_end_to_end(tmp_path: Path) -> None:
    env_bin = Path(sys.executable).parent
    run = subprocess.run(
        [str(env_bin / "hilo-protocol"), "--multirun", "+participant=S1,S2,S3,S4,S5,S6",
         "day=1,2"], cwd=tmp_path, capture_output=True, text=True, timeout=900, check=False)
    assert run.returncode == 0, run.stderr[-2000:]
    run = subprocess.run([str(env_bin / "hilo-analyse"), "data/hilo-gait-training"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=600,
                         check=False)
    assert run.returncode == 0, run.stderr[-2000:]
    out = tmp_path / "analysis" / "hilo-gait-training"
    units = pd.read_csv(out / "validation_units.csv")
    assert units["participant"].nunique() == 6 and sorted(units["day"].unique()) == [1, 2]
    assert (units["n"] == 3).all()
    assert len(pd.read_csv(out / "anova.csv")) == 4
