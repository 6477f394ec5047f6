"""A lab's own package adds an optimiser and a driver by entry points, nothing else.

The package here is real as far as Python can tell: a module and its ``.dist-info``
(``entry_points.txt``) on ``PYTHONPATH``, found by ``importlib.metadata`` in a real
``hilo-protocol`` process. Its optimiser is CMA-ES under another name and its driver the
simulator under another name, so the study they run must be, trial for trial, the study
the built-in ones run.
"""

from __future__ import annotations

import csv
import re
import textwrap
from pathlib import Path

import pytest

from tests.conftest import CLI

PLUGIN = '''
from hilo_protocol.drivers.sim import SimulatedExoskeleton
from hilo_protocol.optimizer.cmaes import CMAESOptimizer


class LabCMA(CMAESOptimizer):
    """The paper's CMA-ES under the lab's name."""

    name = "labcma"


class LabSim(SimulatedExoskeleton):
    """The simulator under the lab's name."""

    name = "labsim"


class NotAnOptimizer:
    name = "imposter"
'''

ENTRY_POINTS = """
[hilo_protocol.optimizers]
labcma = lab_plugins:LabCMA
labrandom = lab_random_search:RandomSearch
missing = lab_plugins:Nowhere
imposter = lab_plugins:NotAnOptimizer

[hilo_protocol.drivers]
labsim = lab_plugins:LabSim
"""


@pytest.fixture
def plugin_path(tmp_path: Path) -> str:
    site = tmp_path / "site"
    info = site / "lab_plugins-1.0.dist-info"
    info.mkdir(parents=True)
    (site / "lab_plugins.py").write_text(PLUGIN)
    # an optimiser written from scratch on the seam, as a lab's package would ship it
    (site / "lab_random_search.py").write_text(
        (Path(__file__).parent / "lab_random_search.py").read_text())
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: lab-plugins\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(textwrap.dedent(ENTRY_POINTS))
    return str(site)


QUICK = ["+participant=S1", "protocol=quick", "day=1", "record=false"]


def _trials(data: Path) -> list[dict[str, str]]:
    with (data / "quick" / "S1" / "trials.csv").open() as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_a_lab_optimiser_and_driver_run_the_study_the_built_in_ones_run(
        cli: CLI, plugin_path: str) -> None:
    lab = cli.run(*QUICK, "optimizer.name=labcma", "device.driver=labsim",
                  f"data_dir={cli.data / 'lab'}", PYTHONPATH=plugin_path)
    assert lab.returncode == 0, lab.stderr[-2000:]
    ours = cli.run(*QUICK, f"data_dir={cli.data / 'ours'}")
    assert ours.returncode == 0, ours.stderr[-2000:]
    lab_rows, our_rows = _trials(cli.data / "lab"), _trials(cli.data / "ours")
    assert len(lab_rows) == len(our_rows) > 0
    assert lab_rows == our_rows  # every trial: its stiffness, samples drawn and cost
    state = (cli.data / "lab" / "quick" / "S1" / "optimizer.state").read_bytes()
    assert re.search(rb"\nHILO-OPTIMIZER \d+ labcma\n", state)  # the snapshot names it


@pytest.mark.parametrize("name, cause", [
    ("missing", "could not be loaded"),
    ("imposter", "is not a subclass of hilo_protocol.optimizer.Optimizer"),
    ("nobody", "must be one of cmaes, cmaes_noise, imposter, labcma, labrandom, missing, "
               "surrogate, tpe"),
])
def test_a_bad_optimiser_entry_point_is_one_line_before_anything_is_written(
        cli: CLI, plugin_path: str, name: str, cause: str) -> None:
    run = cli.run(*QUICK, f"optimizer.name={name}", PYTHONPATH=plugin_path)
    assert run.returncode == 2, run.stderr[-2000:]
    assert "optimizer.name" in run.stderr and cause in run.stderr
    assert "Traceback" not in run.stderr and run.stderr.strip().count("\n") == 0, run.stderr
    assert not cli.data.exists()


def test_an_optimiser_of_the_labs_own_runs_a_two_day_study_from_its_module_and_yaml(
        cli: CLI, plugin_path: str) -> None:
    """Only its module (tests/lab_random_search.py, published by an entry point) and a
    YAML file in the lab's config folder: both days run, day 2 continues the optimiser
    from its snapshot, and the journal has the base's σ and covariance for it."""
    import json

    lab = cli.cwd / "mylab" / "optimizer"
    lab.mkdir(parents=True)
    (lab / "random.yaml").write_text("name: labrandom\npopsize: 5\n")
    run = cli.run("--config-dir", "mylab", "+participant=S1", "protocol=quick", "day=all",
                  "record=false", "optimizer=random", PYTHONPATH=plugin_path)
    assert run.returncode == 0, run.stderr[-2000:]
    folder = cli.participant("S1", "quick")
    rows = [r for r in _trials(cli.data) if r["phase"] == "optimisation"]
    generations = sorted({int(r["generation"]) for r in rows})
    assert len(rows) == 5 * len(generations) and len({r["day"] for r in rows}) == 2
    state = (folder / "optimizer.state").read_bytes()
    assert re.search(rb"\nHILO-OPTIMIZER \d+ labrandom\n", state)
    told = [json.loads(line) for line in (folder / "journal.jsonl").read_text().splitlines()]
    told = [e for e in told if e["event"] == "generation_told"]
    assert [e["generation"] for e in told] == generations
    assert told[-1]["covariance"] == [[400.0 ** 2 / 12, 0.0], [0.0, 400.0 ** 2 / 12]]
