"""A lab's first hour (issue 17): install extras, the README, --help, hints, plans.

Every test runs the real command lines in an empty folder (the ``cli`` fixture). A
missing extra is made by a folder first on ``PYTHONPATH`` whose packages of those names
fail to import, as an absent package does.
"""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from tests.conftest import CLI, Run

ROOT = Path(__file__).resolve().parents[1]


def hidden(where: Path, *modules: str) -> dict[str, str]:
    """Environment in which ``modules`` do not import (each raises ImportError)."""
    for name in modules:
        package = where.joinpath(*name.split("."))
        package.mkdir(parents=True, exist_ok=True)
        (package / "__init__.py").write_text(
            f"raise ModuleNotFoundError({f'No module named {name} (hidden by the test)'!r})\n")
    return {"PYTHONPATH": os.pathsep.join([str(where), os.environ.get("PYTHONPATH", "")])}


def tool(name: str) -> list[str]:
    """A console script of this install (beside this Python, or on the PATH)."""
    script = Path(sys.executable).with_name(name)
    return [str(script)] if script.exists() else [name]


def run_tool(cli: CLI, name: str, *args: str, **env: str) -> Run:
    proc = subprocess.run([*tool(name), *args], cwd=cli.cwd, env=cli.env(**env),
                          capture_output=True, text=True, timeout=120, check=False)
    return Run(proc.returncode, proc.stdout, proc.stderr)


def assert_one_line_error(run: Run, *needles: str) -> None:
    assert run.returncode == 2, run.stdout + run.stderr
    assert "Traceback" not in run.stderr, run.stderr
    assert len(run.stderr.strip().splitlines()) == 1, run.stderr
    for needle in needles:
        assert needle in run.stderr, run.stderr


# ---------------------------------------------------------------------------------------
# 1. Install: a base install that runs a study; extras for the rest


def pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def names(requirements: list[str]) -> set[str]:
    return {re.split(r"[<>=!~\[ ;]", r, maxsplit=1)[0].lower() for r in requirements}


def test_the_base_install_leaves_analysis_rehearsal_and_slurm_to_extras() -> None:
    project = pyproject()["project"]
    base, extras = names(project["dependencies"]), project["optional-dependencies"]
    assert {"hydra-core", "numpy", "cma", "numba", "mcap", "rich"} <= base
    assert not base & {"matplotlib", "pandas", "scipy", "pingouin", "optuna",
                       "hydra-submitit-launcher"}
    assert {"matplotlib", "pandas", "scipy", "pingouin"} <= names(extras["analysis"])
    assert "optuna" in names(extras["rehearse"])
    assert "hydra-submitit-launcher" in names(extras["slurm"])
    # .ci/run installs ".[test]": it must carry every other extra
    assert "hilo-protocol[analysis,rehearse,slurm]" in extras["test"]


def test_a_day_runs_without_any_extra(cli: CLI, tmp_path: Path) -> None:
    env = hidden(tmp_path / "hide", "pandas", "matplotlib", "scipy", "pingouin", "optuna")
    run = cli.run("+participant=S1", "protocol=quick", "day=1", **env)
    assert run.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr
    assert (cli.participant("S1", "quick") / "trials.csv").is_file()


def test_hilo_analyse_without_its_extra_names_it(cli: CLI, tmp_path: Path) -> None:
    (cli.cwd / "data").mkdir()
    run = run_tool(cli, "hilo-analyse", "data", **hidden(tmp_path / "hide", "pandas"))
    assert_one_line_error(run, "hilo-analyse", "pandas", 'pip install "hilo-protocol[analysis]"')


def test_hilo_rehearse_without_its_extra_names_it(cli: CLI, tmp_path: Path) -> None:
    run = run_tool(cli, "hilo-rehearse", "data", **hidden(tmp_path / "hide", "scipy"))
    assert_one_line_error(run, "hilo-rehearse", 'pip install "hilo-protocol[rehearse]"')


def test_tpe_without_optuna_names_the_extra(cli: CLI, tmp_path: Path) -> None:
    run = cli.run("+participant=S1", "optimizer=tpe", **hidden(tmp_path / "hide", "optuna"))
    assert_one_line_error(run, "optimizer=tpe", "optuna", 'pip install "hilo-protocol[rehearse]"')
    assert not cli.data.exists()


def test_slurm_without_submitit_names_the_extra(cli: CLI, tmp_path: Path) -> None:
    env = hidden(tmp_path / "hide", "hydra_plugins.hydra_submitit_launcher")
    run = cli.run("--multirun", "hydra/launcher=slurm", "+participant=S1", **env)
    assert_one_line_error(run, "hydra/launcher=slurm", 'pip install "hilo-protocol[slurm]"')
    assert not cli.data.exists()
    assert not (cli.cwd / "multirun").exists()


# ---------------------------------------------------------------------------------------
# 2. The README's first command says where it runs


def readme_blocks(section: str) -> list[str]:
    text = (ROOT / "README.md").read_text()
    body = text.split(f"## {section}\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.*?)```", body, flags=re.S)


def test_the_readme_install_commands_say_where_they_run() -> None:
    blocks = readme_blocks("The two commands")
    assert len(blocks) == 2
    for block in blocks:
        installs_this_folder = re.search(r'pip install (\.|"\.\[)', block)
        assert installs_this_folder, block
        first = block.strip().splitlines()[0]
        # `pip install .` installs the working folder: the block must say which one
        assert first.startswith("cd ") or "folder of this README" in first, block
    assert "work from any folder once installed" not in (ROOT / "README.md").read_text()


def test_the_readme_first_command_runs_from_an_empty_folder(cli: CLI) -> None:
    """The part after the install: no file of the repository is needed at run time."""
    first = readme_blocks("The two commands")[0]
    command = first.strip().splitlines()[-1].split("&& hilo-protocol ", 1)[1].split()
    assert command == ["+participant=S1", "day=1"]
    run = cli.run(*command, "protocol=quick")  # the quick timeline: the same code path
    assert run.returncode == 0, run.stderr


# ---------------------------------------------------------------------------------------
# 3. --help opens with a lab's usage; --version is ours


def test_help_opens_with_the_keys_a_lab_types(cli: CLI) -> None:
    run = cli.run("--help")
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[0].startswith("usage: hilo-protocol +participant=ID")
    hydra_part = next(i for i, line in enumerate(lines) if "powered by Hydra" in line)
    ours = "\n".join(lines[:hydra_part])
    assert hydra_part < 50  # the usage fits a screen or two, before Hydra's pages
    for key in ("+participant=ID", "day=N", "mode=plan", "protocol=NAME", "device=NAME",
                "Examples:", "Exit codes:", "130", "--config-dir"):
        assert key in ours, key
    assert "S1, S2, S3, S4, S5, S6" in ours and "paper, quick" in ours
    assert "cli is powered by Hydra" not in run.stdout
    assert "== Config ==" in "\n".join(lines[hydra_part:])  # Hydra's help still follows
    assert max(len(line) for line in lines[:hydra_part]) <= 100


def test_help_lists_a_labs_own_studies(cli: CLI) -> None:
    (cli.cwd / "mylab" / "protocol").mkdir(parents=True)
    (cli.cwd / "mylab" / "protocol" / "stroke-pilot.yaml").write_text(
        (ROOT / "protocols" / "quick.yaml").read_text().replace("name: quick", "name: sp"))
    run = cli.run("--config-dir", "mylab", "--help")
    assert run.returncode == 0, run.stderr
    assert "(paper, quick, stroke-pilot)" in run.stdout


def test_version_is_the_packages(cli: CLI) -> None:
    from importlib import metadata

    run = cli.run("--version")
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith(f"hilo-protocol {metadata.version('hilo-protocol')} ")
    assert not run.stdout.startswith("Hydra")


# ---------------------------------------------------------------------------------------
# 5. participant=S2 without the '+'


@pytest.mark.parametrize("arg", ["participant=S2", "participant=S9", "participant=S1,S2"])
def test_participant_without_the_plus_suggests_it(cli: CLI, arg: str) -> None:
    run = cli.run(arg, "day=1")
    assert_one_line_error(run, f"write +{arg}")
    assert not cli.data.exists()


def test_participant_without_the_plus_in_a_multirun(cli: CLI) -> None:
    run = cli.run("--multirun", "participant=S1,S2", "day=1")
    assert_one_line_error(run, "write +participant=S1,S2")
    assert not cli.data.exists()


# ---------------------------------------------------------------------------------------
# 4. mode=plan of a day whose earlier days are not done: the plan, a note, exit 0


@pytest.mark.parametrize("console", ["plain", "rich"])
def test_plan_of_day_two_before_day_one(cli: CLI, console: str) -> None:
    run = cli.run("+participant=S3", "day=2", "mode=plan", f"console={console}")
    assert run.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr
    assert "day 1 must complete first" in run.stdout
    assert "d2/bout1/trial1" in run.stdout and "d2/final/no_assistance" in run.stdout
    assert not re.search(r"\bd1/", run.stdout)  # day 2's own steps, as they will run
    assert "generation 6" in run.stdout  # day 2 continues day 1's five generations
    assert not cli.data.exists()


def test_plan_of_day_two_after_day_one_has_no_note(cli: CLI) -> None:
    assert cli.run("+participant=S3", "protocol=quick", "day=1").returncode == 0
    journal = cli.participant("S3", "quick") / "journal.jsonl"
    before = journal.read_bytes()
    run = cli.run("+participant=S3", "protocol=quick", "day=2", "mode=plan")
    assert run.returncode == 0, run.stderr
    assert "must complete first" not in run.stdout
    assert "now: starting day 2 for S3" in run.stdout
    assert journal.read_bytes() == before


def test_running_day_two_before_day_one_is_still_refused(cli: CLI) -> None:
    run = cli.run("+participant=S3", "day=2")
    assert_one_line_error(run, "day 2 cannot start", "run day=1 first")
    assert not cli.data.exists()


def test_rich_plan_fits_80_columns_without_cutting_ids(cli: CLI) -> None:
    run = cli.run("+participant=S3", "day=2", "mode=plan", "console=rich", COLUMNS="80")
    assert run.returncode == 0, run.stderr
    text = re.sub(r"\x1b\[[0-9;]*m", "", run.stdout)
    assert "d2/validation/round3/no_assistance" in text and "…" not in text
    assert max(len(line) for line in text.splitlines()) <= 80


def test_plain_plan_columns_line_up_past_long_step_ids(cli: CLI) -> None:
    run = cli.run("+participant=S3", "day=2", "mode=plan", "console=plain")
    assert run.returncode == 0, run.stderr
    steps = [line for line in run.stdout.splitlines() if re.match(r"\d:\d\d:\d\d  ", line)]
    assert any("round3/no_assistance" in line for line in steps)
    # where each step's "what" and duration columns start
    what = {line.index(" trial ") if " trial " in line else line.index(" break") for line in steps}
    duration = {re.search(r"  \d:\d\d:\d\d", line[20:]).start() for line in steps}
    assert len(what) == 1 and len(duration) == 1, "\n".join(steps)


# ---------------------------------------------------------------------------------------
# 12. Small things: the lock file, "1 trial", the post-hoc table, the G labels


def test_a_clean_exit_leaves_no_lock_file(cli: CLI) -> None:
    assert cli.run("+participant=S1", "protocol=quick", "day=1").returncode == 0
    folder = cli.participant("S1", "quick")
    assert (folder / "journal.jsonl").is_file()
    assert not (folder / ".lock").exists()


def test_the_lock_is_exclusive_across_a_release_and_removal(tmp_path: Path) -> None:
    from hilo_protocol.storage.lock import ParticipantLock, ParticipantLocked

    first = ParticipantLock(tmp_path)
    first.acquire()
    # a second process opened the file before the first removed it...
    late = os.open(tmp_path / ".lock", os.O_RDWR)
    first.release()
    assert not (tmp_path / ".lock").exists()
    import fcntl

    fcntl.flock(late, fcntl.LOCK_EX | fcntl.LOCK_NB)  # ...and now holds the removed file
    try:
        second = ParticipantLock(tmp_path)
        second.acquire()  # a new file: the removed one no longer counts
        with pytest.raises(ParticipantLocked):
            ParticipantLock(tmp_path).acquire()
        second.release()
    finally:
        os.close(late)


def test_one_trial_today_is_singular() -> None:
    from hilo_protocol.console.summary import DaySummary, count

    assert [count(n, "trial") for n in (0, 1, 2)] == ["0 trials", "1 trial", "2 trials"]
    summary = DaySummary(study="quick", participant="S1", day=1, complete=False, best=None,
                         last_mean=None, trials=1)
    assert summary.lines()[0].endswith(": 1 trial today")


def test_the_posthoc_table_names_every_column_and_writes_days_as_integers(
        tmp_path: Path) -> None:
    from types import SimpleNamespace

    from hilo_protocol.analysis import report, stats
    from tests.test_analysis import random_two_way

    data = random_two_way(seed=9)
    design = stats.design(data.rename(columns={"controller": "condition"}).assign(sd=0.0, n=1))
    posthoc = stats.posthoc(design)
    md = report._posthoc_md(SimpleNamespace(posthoc=posthoc))
    header = md.splitlines()[0]
    assert all(cell.strip() for cell in header.strip("|").split("|")), header
    assert "significance" in header and "day 1.0" not in md and "day 1 vs day 2" in md
    assert "| controllers, per day | day 1 |" in md
    table = report.posthoc_frame(posthoc)
    table.to_csv(tmp_path / "posthoc.csv", index=False)
    with open(tmp_path / "posthoc.csv") as f:
        levels = {row[c] for row in csv.DictReader(f) for c in ("at", "a", "b")}
    assert levels >= {"1", "2", "all", "baseline"} and not levels & {"1.0", "2.0"}
    assert set(table[table["family"] == "controllers, per day"]["at"]) == {"1", "2"}
    assert set(table[table["family"] == "days, per controller"]["a"]) == {"1"}


def _participant_for_labels(best: tuple[float, float]):
    import numpy as np
    import pandas as pd

    from hilo_protocol.analysis.loading import Generation, ParticipantData

    means = [np.array([200.0, 200.0]), np.array([150.0, 120.0]), np.array([100.0, 90.0])]
    generations = [Generation(number=k + 1, day=1 + (k >= 1), mean=means[k],
                              covariance=np.eye(2) * 400.0, sampled=np.array([means[k]]),
                              applied=np.array([means[k]]), costs=np.array([1.0]), told=True,
                              mean_after=means[k + 1], covariance_after=np.eye(2) * 300.0)
                   for k in range(2)]
    trials = pd.DataFrame([{"phase": "optimisation", "cost": 0.5, "k_hip": best[0],
                            "k_knee": best[1], "step": "d2/bout1/trial1"}])
    return ParticipantData(id="S1", root=Path("."), trials=trials, generations=generations,
                           initial_mean=means[0], initial_covariance=np.eye(2) * 400.0,
                           bounds=(np.array([0.0, 0.0]), np.array([400.0, 400.0])),
                           days_completed=[1, 2], day_results={}, timing="trial order")


def test_no_mean_label_covers_the_best_trials_star() -> None:
    """The star on the last mean G3, and 6 and 12 points from it in 8 directions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from hilo_protocol.analysis import figures

    def draw(best: tuple[float, float]):
        fig, ax = plt.subplots(figsize=(4, 4))
        figures.draw_convergence(ax, _participant_for_labels(best), legend=False)
        ax.apply_aspect()  # what a draw does first: the transforms as they will be drawn
        return fig, ax

    last = np.array([100.0, 90.0])
    fig, ax = draw(tuple(last))
    at = ax.transData.transform(last)
    stars = [last] + [ax.transData.inverted().transform(
        at + d * fig.dpi / 72 * np.array([np.cos(np.radians(a)), np.sin(np.radians(a))]))
        for d in (6.0, 12.0) for a in range(0, 360, 45)]
    plt.close(fig)
    for star in stars:
        fig, ax = draw(tuple(star))
        renderer = fig.canvas.get_renderer()
        x, y = ax.transData.transform(star)
        r = np.sqrt(figures.STAR_SIZE) / 2 * fig.dpi / 72
        labels = [t for t in ax.texts if (t.get_gid() or "").startswith("mean-G")]
        assert {t.get_text() for t in labels} == {"G1", "G2", "G3"}
        for label in labels:
            label.update_positions(renderer)  # what its draw does first
            label.update_bbox_position_size(renderer)
            box = label.get_bbox_patch().get_window_extent(renderer)
            clear = box.x1 < x - r or box.x0 > x + r or box.y1 < y - r or box.y0 > y + r
            assert clear, (label.get_text(), star, box, (x, y, r))
        plt.close(fig)


# ---------------------------------------------------------------------------------------
# 6. A lab's own folder: protocol/ or protocols/, device/ or devices/


def lab_study(cli: CLI, folder: str = "protocols", name: str = "three-day",
              head: str = "", tail: str = "") -> Path:
    """``mylab/<folder>/<name>.yaml``: the quick timeline under another name."""
    text = (ROOT / "protocols" / "quick.yaml").read_text().replace("name: quick",
                                                                    f"name: {name}")
    file = cli.cwd / "mylab" / folder / f"{name}.yaml"
    file.parent.mkdir(parents=True, exist_ok=True)
    file.write_text(head + text + tail)
    return file


@pytest.mark.parametrize("folder", ["protocol", "protocols"])
def test_a_labs_study_in_either_folder_spelling(cli: CLI, folder: str) -> None:
    lab_study(cli, folder)
    run = cli.run("--config-dir", "mylab", "protocol=three-day", "+participant=S1", "day=1")
    assert run.returncode == 0, run.stderr
    assert (cli.participant("S1", "three-day") / "trials.csv").is_file()


def test_a_labs_device_in_devices(cli: CLI) -> None:
    devices = cli.cwd / "mylab" / "devices"
    devices.mkdir(parents=True)
    (devices / "sim-lab2.yaml").write_text(
        (ROOT / "devices" / "sim.yaml").read_text().replace("name: sim", "name: sim-lab2"))
    run = cli.run("--config-dir", "mylab", "device=sim-lab2", "protocol=quick",
                  "+participant=S1", "mode=plan")
    assert run.returncode == 0, run.stderr
    assert "device sim-lab2" in run.stdout


def test_an_unknown_study_names_the_folders_searched(cli: CLI) -> None:
    lab_study(cli, "protocols")
    run = cli.run("--config-dir", "mylab", "protocol=three-days", "+participant=S1")
    assert_one_line_error(run, "unknown protocol 'three-days'", "three-day",
                          "mylab/protocol/", "mylab/protocols/", "shipped protocols/")


def test_the_same_study_in_both_folders_is_refused(cli: CLI) -> None:
    lab_study(cli, "protocol")
    lab_study(cli, "protocols")
    run = cli.run("--config-dir", "mylab", "protocol=three-day", "+participant=S1")
    assert_one_line_error(run, "two files for protocol 'three-day'", "keep one")
    assert not cli.data.exists()


# ---------------------------------------------------------------------------------------
# 7. A study file chooses its own cost, optimiser, controller and path


STUDY_DEFAULTS = """\
defaults:
  - cost: lab
  - optimizer: pycma
overrides:
  cost.w_stiffness: 0.2
  optimizer.sigma0: 100
"""


def lab_cost(cli: CLI) -> None:
    costs = cli.cwd / "mylab" / "cost"
    costs.mkdir(parents=True, exist_ok=True)
    (costs / "lab.yaml").write_text((ROOT / "conf" / "cost" / "paper.yaml").read_text()
                                    .replace("w_tracking: 1.0", "w_tracking: 5.0"))


def settings_of(cli: CLI, study: str = "three-day") -> dict:
    import json

    journal = cli.participant("S1", study) / "journal.jsonl"
    first = next(json.loads(line) for line in journal.read_text().splitlines()
                 if '"session_started"' in line)
    return first["settings"]


@pytest.mark.parametrize("folder", ["protocol", "protocols"])
def test_a_study_file_sets_its_cost_and_optimiser(cli: CLI, folder: str) -> None:
    lab_cost(cli)
    lab_study(cli, folder, head=STUDY_DEFAULTS)
    run = cli.run("--config-dir", "mylab", "protocol=three-day", "+participant=S1", "day=1")
    assert run.returncode == 0, run.stderr
    settings = settings_of(cli)
    assert settings["cost.w_tracking"] == 5.0 and settings["cost.w_stiffness"] == 0.2
    assert settings["optimizer.preset"] == "pycma" and settings["optimizer.sigma0"] == 100
    # day 2's plan with the same short command: the same study, no drift refused
    run = cli.run("--config-dir", "mylab", "protocol=three-day", "+participant=S1", "day=2",
                  "mode=plan")
    assert run.returncode == 0, run.stderr
    assert "now: starting day 2 for S1" in run.stdout


def test_the_command_line_wins_over_the_study_file(cli: CLI) -> None:
    lab_cost(cli)
    lab_study(cli, head=STUDY_DEFAULTS)
    run = cli.run("--config-dir", "mylab", "protocol=three-day", "+participant=S1", "day=1",
                  "cost=paper", "cost.w_stiffness=0.3")
    assert run.returncode == 0, run.stderr
    settings = settings_of(cli)
    assert settings["cost.w_tracking"] == 1.0 and settings["cost.w_stiffness"] == 0.3
    assert settings["optimizer.preset"] == "pycma"


@pytest.mark.parametrize(("head", "needle"), [
    ("defaults:\n  - participant: S2\n", "defaults entry 'participant: S2' would be ignored"),
    ("defaults:\n  - cost: nolab\n", "unknown cost 'nolab' (available: lab, paper)"),
    ("defaults:\n  - override /cost: lab\n", "write 'cost: lab'"),
    ("defaults:\n  - /cost: lab\n", "write 'cost: lab'"),
    ("overrides:\n  cost.foo: 1\n", "overrides: unknown key cost.foo"),
    ("overrides:\n  days: 3\n", "overrides key 'days' would be ignored"),
    ("cost:\n  w_tracking: 2\n", "protocol.cost: a study file sets its cost in 'defaults:'"),
])
def test_a_study_key_that_would_be_ignored_is_an_error(cli: CLI, head: str,
                                                       needle: str) -> None:
    lab_cost(cli)
    file = lab_study(cli, "protocol", head=head)
    run = cli.run("--config-dir", "mylab", "protocol=three-day", "+participant=S1")
    assert_one_line_error(run, needle)
    if "protocol.cost" not in needle:
        assert str(Path("mylab") / "protocol" / file.name) in run.stderr
    assert not cli.data.exists()


# ---------------------------------------------------------------------------------------
# 10. The console at 80×24 and 100 columns


@pytest.fixture(autouse=True)
def fake_driver(monkeypatch: pytest.MonkeyPatch) -> None:
    """The in-process console and page tests run on the fake exoskeleton of tests/fakes."""
    from hilo_protocol import drivers

    monkeypatch.setitem(drivers.BUILTIN_DRIVERS, "fake", "tests.fakes:FakeExoskeleton")


def _console_app(tmp_path: Path, *overrides: str):  # type: ignore[no-untyped-def]
    from tests.test_console import app_for

    return app_for(tmp_path, "day=1", *overrides)


def _screens(tmp_path: Path, width: int, height: int, *overrides: str) -> dict[str, str]:
    """The screen at the start, during trial 3 of bout 2 and at the end of a quick day."""
    from hilo_protocol import drivers
    from hilo_protocol.engine.session import run_session
    from tests.test_console import Snapshots, live_console

    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(drivers.BUILTIN_DRIVERS, "fake", "tests.fakes:FakeExoskeleton")
        app = _console_app(tmp_path, "device.driver=fake", *overrides)
        console = live_console(app, width=width, height=height)
        shots = Snapshots(console, {("session_started", ""): "start",
                                    ("trial_started", "d1/bout2/trial3"): "trial",
                                    ("trial_completed", "d1/bout2/trial5"): "later",
                                    ("day_completed", ""): "end"})
        assert run_session(app, observers=[console, shots], operator=console.operator) == 0
    shots.screens["console"] = console  # type: ignore[assignment]
    return shots.screens


@pytest.fixture(scope="module")
def screens_80(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    return _screens(tmp_path_factory.mktemp("c80"), 80, 24)


def test_80x24_the_optimiser_says_how_many_trials_are_hidden(screens_80: dict) -> None:
    trial = screens_80["trial"]
    lines = trial.splitlines()
    assert len(lines) == 24 and max(len(line) for line in lines) <= 80
    assert re.search(r"… \d above, \d below \(of 7 trials\)", trial), trial
    assert "running…" in trial  # the running trial stays in view


def test_before_the_first_generation_it_says_which_comes_next(screens_80: dict) -> None:
    start = screens_80["start"]
    assert "generation 1 of 4 next" in start and "generation 0" not in start


def test_80x24_a_review_keeps_its_countdown_and_keys(screens_80: dict) -> None:
    from tests.test_console import render

    console = screens_80["console"]
    view = console.view
    view.review = {"step": "d1/validation/round1/no_assistance", "cost": {"total": 1.2345}}
    view.review_deadline = view._monotonic() + 8
    view.finished = None
    try:
        screen = render(console)
    finally:
        view.review = view.review_deadline = None
    assert len(screen.splitlines()) == 24
    for needle in ("REVIEW", "d1/validation/round1/no_assistance", "accepted in 0:0",
                   "a accept", "r reject"):
        assert needle in screen, (needle, screen)


@pytest.mark.parametrize("width", [80, 100])
def test_the_header_keeps_the_feedback_page_and_the_state(tmp_path: Path, width: int) -> None:
    from tests.test_console import live_console, render

    app = _console_app(tmp_path, "protocol=paper", "realtime=true", "device.driver=fake")
    console = live_console(app, width=width, height=24)
    console.view.feedback_url = "http://192.168.100.200:8765/"
    head = render(console).splitlines()[0]
    assert "…" not in head and len(head) <= width
    for needle in ("hilo-gait-training", "S1", "1", "http://192.168.100.200:8765/", "WAITING"):
        assert needle in head, head


def test_columns_stay_put_as_values_change(screens_80: dict) -> None:
    def column(screen: str, row: str, header: str) -> int:
        line = next(line for line in screen.splitlines() if row in line)
        return line.index(header, line.index("│", 2))

    # the trials' table: a trial running, then all with costs
    for header in ("K hip", "K knee", "cost"):
        assert column(screens_80["trial"], "K knee", header) == column(
            screens_80["end"], "K knee", header)
    # the live figures: no samples yet, then numbers
    for header in ("hip", "knee"):
        assert column(screens_80["start"], "trained leg", header) == column(
            screens_80["end"], "trained leg", header)


def test_a_resumed_day_shows_the_earlier_sessions_warnings(tmp_path: Path) -> None:
    from hilo_protocol.console import LiveConsole
    from hilo_protocol.day_plan import compile_day
    from tests.test_console import render

    app = _console_app(tmp_path)
    history = [{"event": "trial_aborted", "step": "d1/bout1/trial2", "day": 1, "attempt": 1,
                "reason": "device fault: no answer", "time": "2026-01-01T10:11:12"},
               {"event": "session_interrupted", "day": 1, "reason": "SIGTERM",
                "time": "2026-01-01T10:11:13"}]
    import io

    from rich.console import Console

    out = Console(file=io.StringIO(), width=100, height=30, force_terminal=True)
    console = LiveConsole(app, compile_day(app.protocol, "S1", 1, app.optimizer.popsize),
                          history, "", out)
    screen = render(console)
    assert "10:11:12 d1/bout1/trial2 aborted: device fault: no answer" in screen
    assert "10:11:13 session stopped: SIGTERM" in screen


# ---------------------------------------------------------------------------------------
# 11. The feedback page at 1280×800 and 1920×1080, and after the session


class _StubState:
    """A feedback state that always gives one frame: the test's, on a real path."""

    def __init__(self, path: dict, frame: dict) -> None:
        self.path, self.latest_frame = path, frame

    def path_message(self) -> dict:
        return self.path

    def frame(self, now: float | None = None) -> dict:
        return dict(self.latest_frame)


def _trial_frame(path: dict, title: str) -> dict:
    hip, knee = path["points"][120]
    return {"seq": 1, "mode": "trial", "title": title, "next": None, "step_left_s": 42.0,
            "step_s": 60.0, "block": "round", "block_left_s": 200.0, "day_left_s": 3725.0,
            "assisted": True, "t": 1.0, "pose": [hip, knee], "ref": [hip, knee],
            "inside": True, "trail": [[hip, knee]],
            "score": {"current": 87.0, "last": 91.0, "starts_in_s": 0}}


@pytest.mark.parametrize("size", [(1280, 800), (1920, 1080)])
def test_the_feedback_page_at_lab_screen_sizes(tmp_path: Path, size: tuple[int, int]) -> None:
    from hilo_protocol.day_plan import compile_day
    from hilo_protocol.engine.session import prepare
    from hilo_protocol.web import FeedbackServer, FeedbackState
    from tests.test_console import app_for
    from tests.test_feedback import Chromium, _need_chromium

    binary = _need_chromium()
    app = app_for(tmp_path, "protocol=paper")
    prep = prepare(app)
    path = FeedbackState(app, compile_day(app.protocol, "S1", 1, 7), prep.path).path_message()
    longest = "Test round 3 · Trial 4 of 4"  # the longest title a day shows
    state = _StubState(path, _trial_frame(path, longest))
    server = FeedbackServer(state, "127.0.0.1", 0, 30).start()  # type: ignore[arg-type]
    browser = Chromium(binary, *size)
    try:
        browser.open(server.url)
        h = "window.hiloFeedback"
        browser.wait_for(f"{h} && {h}.pathDrawn > 0 && {h}.posesDrawn > 3")
        width, height = size
        # titles and one-line captions never wrap (one line high, nothing cut)
        for element in ("title", "clockcap", "block", "day"):
            box = browser.js(f"(() => {{ const e = document.getElementById('{element}'); "
                             "const s = parseFloat(getComputedStyle(e).fontSize); "
                             "return [e.scrollWidth, e.clientWidth, "
                             "e.getBoundingClientRect().height, s, e.textContent]; })()")
            assert box[0] <= box[1] + 1 and box[2] < 1.6 * box[3], (element, box)
        assert browser.js("document.getElementById('title').textContent") == longest
        # secondary text readable at 2–3 m: at least 4 % of the screen's height
        for selector in ("#clockcap", "#day", "#scorecap", ".score .label", "#block"):
            px = browser.js(f"parseFloat(getComputedStyle(document.querySelector('{selector}'))"
                            ".fontSize)")
            assert px >= 0.04 * height * 0.85 or selector == "#block", (selector, px)
            assert px >= 0.033 * height, (selector, px)
        # the dot is no wider than the ±dead-band around the path, the ring shows it
        record = browser.js(h)
        assert 2 * record["dotRadiusPx"] <= 2 * record["bandPx"]
        assert record["ringRadiusPx"] > record["bandPx"]
        assert width  # the page was laid out at this size
        # the session stops: the last screen stays, saying so, no reconnection
        server.stop()
        browser.wait_for(f"{h}.ended === true", timeout=10)
        time.sleep(3.6)  # longer than the page waits before saying it lost the session
        assert browser.js("document.getElementById('ended').style.display") == "block"
        assert browser.js("document.getElementById('ended').innerText") == "Session ended"
        assert browser.js("document.getElementById('offline').style.display") == "none"
        assert browser.js("document.getElementById('title').textContent") == longest
        assert browser.js(f"{h}.mode") == "trial"
    finally:
        browser.kill()
        server.stop()


@pytest.mark.alone
@pytest.mark.slow  # a real-time day in a pseudo-terminal: about 20 s
def test_the_summary_after_a_resize_fits_the_new_width(cli: CLI) -> None:
    """A terminal made narrower mid-session: the screen follows, the summary fits it."""
    import fcntl
    import signal
    import struct
    import termios

    from tests.test_console import ANSI, SHORT, Terminal, hilo

    term = Terminal(hilo(*SHORT, "realtime=true", "protocol.prompts=[]",
                         "protocol.optimisation.break_s=1"), cli, rows=30,
                    cols=120)
    try:
        term.wait_for(r"running: d1/bout1/trial1")
        fcntl.ioctl(term.slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))
        os.killpg(term.proc.pid, signal.SIGWINCH)
        assert term.proc.wait(timeout=60) == 0, term.text()[-2000:]
        time.sleep(0.3)
        raw = bytes(term.raw).decode("utf-8", errors="replace")
    finally:
        term.close()
    after = raw.rsplit("\x1b[?1049l", 1)[-1]  # what is printed once the screen is gone
    lines = [line for line in ANSI.sub("", after).replace("\r", "").split("\n") if line]
    assert any("day 1 complete" in line for line in lines), lines
    assert max(len(line) for line in lines) <= 80, lines
