"""The runs whose results docs/ reports, each done at most once per regeneration.

:class:`Runs` starts a run the first time a block asks for it and keeps the result:

- :attr:`Runs.study` — the six-participant, two-day study exactly as docs/analysis.md
  gives it (``hilo-protocol --multirun +participant=S1,…,S6 day=1,2`` in an empty
  folder), then the analysis ``hilo-analyse`` runs on it (in this process, the same
  functions); the report folder holds the figures docs/figures/ shows.
- :meth:`Runs.population` — bench/bench_optimizers.py's benchmark of one virtual
  population (V<first>…V<first + n − 1>, every optimiser, ``hilo-rehearse``).
- :attr:`Runs.optima` — the true cost of S1–S6 on the 50-Nm/rad grid
  (:func:`hilo_protocol.sim.truth.expected_cost`, the rehearsal's settings).
- :attr:`Runs.speed` — the simulator's and the protocol's timings (bench/bench_sim.py,
  bench/bench_protocol.py); measured, so never compared with the docs.

Everything but the timings is deterministic for the same code: the study, the
population and the true costs are seeded.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import bench_optimizers

#: The study of docs/analysis.md: its participants and days (one Hydra multirun).
STUDY_PARTICIPANTS = ("S1", "S2", "S3", "S4", "S5", "S6")
STUDY_COMMAND = ("--multirun", f"+participant={','.join(STUDY_PARTICIPANTS)}", "day=1,2")
#: The benchmark's populations in docs/optimizers.md: first seeds.
HELD_OUT_SEED = 51
CHOSEN_SEED = 1
POPULATION = 50


def clean_env() -> dict[str, str]:
    """This environment without the ``HILO_*`` variables (data dir, crash points, JIT)."""
    return {k: v for k, v in os.environ.items() if not k.startswith("HILO_")}


def machine(load: float | None = None) -> str:
    """Cores and load average (default: now), for the line under a measured figure."""
    if load is None:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{os.cpu_count()} cores, load average {load:.1f}"


@dataclass
class StudyRun:
    """The six-participant study and its analysis."""

    folder: Path  # the study folder <data>/<study>
    report: Path  # the analysis folder (report.md, figures/)
    analysis: Any  # hilo_protocol.analysis.Analysis
    study_s: float  # wall seconds of the multirun
    analysis_s: float  # wall seconds of the analysis (load, statistics, report, figures)
    machine: str


@dataclass
class Optima:
    """True (expected) cost of each shipped participant on the grid."""

    grid: tuple[float, ...]
    trials: int
    costs: dict[str, np.ndarray]  # participant → (hip, knee) grid of expected costs
    seeds: dict[str, int]
    baseline: float  # K0 (both joints)


@dataclass
class Speed:
    """Timings of the simulator and of the paper's protocol (measured, not checked)."""

    trial_ms: float  # 60-s trial through the driver, median
    loop_ms: float  # of which the closed loop (TrialSimulation.run), median
    python_ms: float  # the closed loop with HILO_NO_JIT, median
    cli_wall_s: float  # day=1 then day=2, two CLI processes, recording on
    cli_cpu_s: float
    all_wall_s: float | None  # day=all in one process
    all_cpu_s: float | None
    inproc_record_s: float  # run_session both days, recording on
    inproc_norecord_s: float  # and off
    real_s: float  # the protocol's real duration (trials and breaks)
    kernel_s: float  # the compiled closed loop's own time, both days (in-process, no recording)
    machine: str
    notes: list[str] = field(default_factory=list)


class Runs:
    """Lazily run, then cached, results for the block producers."""

    def __init__(self, work: Path, population: int = POPULATION,
                 log: Any = print) -> None:
        self.work = work
        self.population_size = population
        self.log = log
        self._populations: dict[int, bench_optimizers.Population] = {}

    # -- the six-participant study -------------------------------------------------------
    @cached_property
    def study(self) -> StudyRun:
        """Run the study of docs/analysis.md in an empty folder and analyse it."""
        import bench_optimizers

        from hilo_protocol.analysis import analyse, load_study, write_report

        folder = self.work / "study"
        folder.mkdir(parents=True, exist_ok=False)
        self.log(f"study: hilo-protocol {' '.join(STUDY_COMMAND)} in {folder}")
        started = time.monotonic()
        done = subprocess.run([*bench_optimizers.script("hilo-protocol"), *STUDY_COMMAND],
                              cwd=folder, env=clean_env(), capture_output=True, text=True,
                              check=False)
        study_s = time.monotonic() - started
        if done.returncode != 0:
            sys.exit(f"study failed ({done.returncode}):\n{done.stderr[-3000:]}")
        data = folder / "data" / "hilo-gait-training"
        self.log(f"study: {study_s:.0f} s; analysing {data}")
        started = time.monotonic()
        result = analyse(load_study(data))
        report = folder / "analysis"
        write_report(result, report)
        analysis_s = time.monotonic() - started
        self.log(f"analysis: {analysis_s:.0f} s")
        return StudyRun(data, report, result, study_s, analysis_s, machine())

    # -- the calibration targets ---------------------------------------------------------
    @cached_property
    def calibration(self) -> list[Any]:
        """bench/bench_calibration.py with its defaults (V1–V50, 20 studies), on 2 cores."""
        import bench_calibration

        self.log("calibration: bench_calibration (V1–V50 truth, 20 six-participant studies)")
        started = time.monotonic()
        results, _ = bench_calibration.measure(50, 1, 20, (), 50.0, 2, 2)
        self.log(f"calibration: {time.monotonic() - started:.0f} s")
        return results

    # -- the optimiser benchmark ----------------------------------------------------------
    def population(self, first_seed: int) -> bench_optimizers.Population:
        """bench/bench_optimizers.py on V<first_seed> … (``population`` participants)."""
        import bench_optimizers

        if first_seed not in self._populations:
            work = self.work / f"optimizers-{first_seed}"
            self._populations[first_seed] = bench_optimizers.run_population(
                self.population_size, first_seed, work=work, log=self.log)
            run = self._populations[first_seed]
            self.log(f"benchmark V{first_seed}…: {run.wall_s:.0f} s multirun, "
                     f"{run.score_s:.0f} s scoring")
        return self._populations[first_seed]

    # -- true optima of S1–S6 ---------------------------------------------------------------
    @cached_property
    def optima(self) -> Optima:
        """The expected cost of S1–S6 at every grid point (worker processes)."""
        from hilo_protocol.rehearse.regret import TRUTH_TRIALS
        from hilo_protocol.sim.truth import DEFAULT_GRID

        apps = {p: shipped_app(p) for p in STUDY_PARTICIPANTS}
        self.log(f"true costs of {', '.join(apps)} on a {len(DEFAULT_GRID)}² grid")
        started = time.monotonic()
        with ProcessPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
            futures = {p: pool.submit(grid_costs, app, DEFAULT_GRID, TRUTH_TRIALS)
                       for p, app in apps.items()}
            costs = {p: f.result() for p, f in futures.items()}
        self.log(f"true costs: {time.monotonic() - started:.0f} s")
        first = next(iter(apps.values()))
        return Optima(DEFAULT_GRID, TRUTH_TRIALS, costs,
                      {p: int(a.participant.seed) for p, a in apps.items()},
                      float(first.controller.baseline_stiffness))

    # -- timings ------------------------------------------------------------------------------
    @cached_property
    def speed(self) -> Speed:
        """bench/bench_sim.py's trial and kernel times, bench/bench_protocol.py's days."""
        import bench_protocol
        import bench_sim

        from hilo_protocol.sim import loop

        self.log("speed: 60-s trials, compiled and pure Python")
        bench_sim.timed_trials(1, 1, True)  # path tables, imports, the compiled kernel
        trial = [t for s in range(1, 6) for t in bench_sim.timed_trials(s, 6, True)]
        loops = [t for s in range(1, 6) for t in bench_sim.kernel_seconds(s, 6, True)]
        os.environ[loop.NO_JIT_ENV] = "1"
        try:
            python = [t for s in range(1, 4) for t in bench_sim.kernel_seconds(s, 1, False)]
        finally:
            del os.environ[loop.NO_JIT_ENV]
        root = self.work / "speed"
        for name in ("cli", "all", "warm-up", "rec", "norec"):
            (root / name).mkdir(parents=True)
        self.log("speed: the paper's protocol for S1, CLI and in-process")
        real_days, _ = bench_protocol.real_duration(bench_protocol.app_for(root / "x", 1))
        cli_wall, cli_cpu = bench_protocol.run_cli(root / "cli")
        one = bench_protocol.run_cli_all(root / "all")
        bench_protocol.run_in_process(root / "warm-up", record=False)
        rec = bench_protocol.run_in_process(root / "rec", record=True)
        kernel = [0.0]
        with bench_protocol.timed_kernel(kernel):
            norec = bench_protocol.run_in_process(root / "norec", record=False)
        return Speed(
            trial_ms=1000 * statistics.median(trial), loop_ms=1000 * statistics.median(loops),
            python_ms=1000 * statistics.median(python),
            cli_wall_s=sum(cli_wall.values()), cli_cpu_s=sum(cli_cpu.values()),
            all_wall_s=None if one is None else one[0], all_cpu_s=None if one is None else one[1],
            inproc_record_s=sum(rec[0].values()), inproc_norecord_s=sum(norec[0].values()),
            real_s=sum(real_days.values()), kernel_s=kernel[0], machine=machine())


def shipped_app(participant: str) -> Any:
    """The CLI's configuration for a shipped participant (the defaults: the paper's)."""
    from hydra import compose, initialize_config_dir

    from hilo_protocol.config.load import register_shipped_groups, validate
    from hilo_protocol.resources import conf_dir

    register_shipped_groups()
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose("config", overrides=[f"+participant={participant}"])
    return validate(cfg, [])


def grid_costs(app: Any, grid: tuple[float, ...], trials: int) -> np.ndarray:
    """Expected cost of ``app``'s participant at every (hip, knee) of ``grid × grid``,
    with the rehearsal's settings (hilo_protocol.rehearse.regret.participant_truth)."""
    from hilo_protocol.config.build import build_cost_weights
    from hilo_protocol.rehearse.regret import truth_context
    from hilo_protocol.sim.truth import expected_cost

    context = truth_context(app)
    kwargs = {"untrained_stiffness": app.participant.untrained_stiffness,
              "weights": build_cost_weights(app), "n_trials": trials,
              "discard_s": app.protocol.optimisation.discard_s,
              "duration_s": app.protocol.optimisation.trial_s}
    seed = int(app.participant.seed)
    return np.array([[expected_cost(seed, (h, k), context, **kwargs) for k in grid]
                     for h in grid])
