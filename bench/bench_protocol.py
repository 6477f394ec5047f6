"""Speed of the paper's two-day protocol against its real duration (the 2000× goal).

The protocol is ``protocol=paper`` for one simulated participant (``+participant=S1``):
day 1 then day 2, every trial and break of :func:`hilo_protocol.engine.plan.compile_day`
(≈ 950 000 samples at 100 Hz). Its real duration is the sum of the plan's step durations
(trials and breaks); a speed-up is that real duration over a wall time. Three ways, each
in a fresh data folder:

1. **CLI** — ``hilo-protocol +participant=S1 day=D console=plain`` in a subprocess per
   day, as a lab runs it, with full-rate MCAP recording; the wall time includes process
   start-up (imports, loading the compiled simulator from numba's cache). The total's
   speed-up is the figure compared with the 2000× goal. Where the CLI has ``day=all``,
   both days in one process too.
2. **In-process** — the same days through :func:`hilo_protocol.engine.session.run_session`
   (the code path the CLI runs, without Hydra's command line and the console), after a
   warm-up day, with the recorder and without it (the session's ``Recorder`` replaced
   by one that records nothing: there is no config switch for that). Best of
   ``--repeat`` alternated runs.
3. **Per trial** — the median time of the protocol's 60-s trials (optimisation) in the
   in-process run without recording, timed around the driver's ``run_trial``, as a
   ratio against the 60 s of walking each simulates.

    python bench/bench_protocol.py            # CLI twice, in-process 3× each
    python bench/bench_protocol.py --quick    # CLI once, in-process once each
"""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_dir

from hilo_protocol.config.load import register_shipped_groups, validate
from hilo_protocol.config.schema import AppConfig
from hilo_protocol.drivers.base import DeviceDriver
from hilo_protocol.engine import session
from hilo_protocol.engine.plan import compile_day
from hilo_protocol.resources import conf_dir

PARTICIPANT = "S1"
DAYS = (1, 2)
GOAL = 2000.0


def cli_command() -> list[str]:
    """The installed console script beside this Python, else ``python -m hilo_protocol``."""
    script = Path(sys.executable).with_name("hilo-protocol")
    if script.exists():
        return [str(script)]
    found = shutil.which("hilo-protocol")
    return [found] if found else [sys.executable, "-m", "hilo_protocol"]


def app_for(data: Path, day: int) -> AppConfig:
    """The CLI's config for ``day`` (the shipped defaults: the paper's protocol)."""
    register_shipped_groups()
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose("config", overrides=[f"+participant={PARTICIPANT}", f"day={day}",
                                           "console=plain", f"data_dir={data}"])
    return validate(cfg, [])


def real_duration(app: AppConfig) -> tuple[dict[int, float], float]:
    """Seconds of protocol (trials + breaks) of each day, from the compiled plans, and
    the seconds of walking (trials) of all days."""
    plans = {day: compile_day(app.protocol, app.participant.id, day, app.optimizer.popsize)
             for day in DAYS}
    walking = sum(s.duration_s for plan in plans.values() for s in plan.steps if s.is_trial)
    return {day: plan.duration_s for day, plan in plans.items()}, walking


Times = tuple[dict[int, float], dict[int, float]]  # wall and CPU seconds of each day


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _cli(folder: Path, day: str) -> tuple[float, float, subprocess.CompletedProcess[str]]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("HILO_")}
    start, start_cpu = time.perf_counter(), _children_cpu()
    proc = subprocess.run([*cli_command(), f"+participant={PARTICIPANT}", f"day={day}",
                           "console=plain"], cwd=folder, env=env, capture_output=True,
                          text=True, check=False)
    return time.perf_counter() - start, _children_cpu() - start_cpu, proc


def run_cli(folder: Path) -> Times:
    """Wall and CPU seconds of each day run by the CLI in a subprocess (recording on)."""
    wall, cpu = {}, {}
    for day in DAYS:
        wall[day], cpu[day], proc = _cli(folder, str(day))
        if proc.returncode != 0:
            raise SystemExit(f"CLI day {day} failed ({proc.returncode}):\n{proc.stderr}")
    return wall, cpu


def run_cli_all(folder: Path) -> tuple[float, float] | None:
    """Wall and CPU seconds of ``day=all`` (every day in one process); None if the CLI
    has no ``day=all``."""
    wall, cpu, proc = _cli(folder, "all")
    return None if proc.returncode != 0 else (wall, cpu)


class NullRecorder:
    """Stands in for :class:`hilo_protocol.recording.Recorder`: records nothing."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def on_event(self, event: dict[str, Any]) -> None:
        """Ignore the event."""

    def on_samples(self, step: Any, block: Any) -> None:
        """Ignore the samples."""

    def close(self) -> None:
        """Nothing to close."""


@contextlib.contextmanager
def without_recording() -> Iterator[None]:
    """The session builds a :class:`NullRecorder` instead of the MCAP recorder."""
    original = session.Recorder
    session.Recorder = NullRecorder  # type: ignore[assignment,misc]
    try:
        yield
    finally:
        session.Recorder = original  # type: ignore[misc]


@contextlib.contextmanager
def timed_trials(times: list[float], duration_s: float = 60.0) -> Iterator[None]:
    """Record the wall seconds of every ``duration_s`` trial any driver runs."""
    original = DeviceDriver.run_trial

    def run_trial(self: DeviceDriver, command: Any, on_block: Any = None) -> Any:
        start = time.perf_counter()
        result = original(self, command, on_block)
        if command.duration_s == duration_s:
            times.append(time.perf_counter() - start)
        return result

    DeviceDriver.run_trial = run_trial  # type: ignore[method-assign]
    try:
        yield
    finally:
        DeviceDriver.run_trial = original  # type: ignore[method-assign]


def run_in_process(folder: Path, record: bool) -> Times:
    """Wall and CPU seconds of each day through ``run_session`` in this process."""
    wall, cpu = {}, {}
    for day in DAYS:
        app = app_for(folder / "data", day)
        with contextlib.ExitStack() as stack:
            if not record:
                stack.enter_context(without_recording())
            start, start_cpu = time.perf_counter(), time.process_time()
            code = session.run_session(app)
            wall[day] = time.perf_counter() - start
            cpu[day] = time.process_time() - start_cpu
        if code != 0:
            raise SystemExit(f"in-process day {day} failed with exit code {code}")
    return wall, cpu


def best(runs: list[Times]) -> Times:
    """The run of least total wall time."""
    return min(runs, key=lambda t: sum(t[0].values()))


def line(name: str, times: Times, real: dict[int, float]) -> float:
    """Print one row of day times and the speed-up; return the total wall seconds."""
    wall, cpu = times
    total = sum(wall.values())
    days = "  ".join(f"day {d} {wall[d]:5.2f} s" for d in DAYS)
    print(f"{name:<28} {days}  total {total:5.2f} s (CPU {sum(cpu.values()):5.2f} s)  "
          f"speed-up {sum(real.values()) / total:6.0f}×")
    return total


def main() -> None:
    """Run the benchmark and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one run of each")
    parser.add_argument("--repeat", type=int, default=None,
                        help="alternated in-process runs of each (default 3, --quick 1)")
    parser.add_argument("--no-cli", action="store_true", help="skip the CLI subprocesses")
    args = parser.parse_args()
    repeat = args.repeat or (1 if args.quick else 3)
    cli_runs = 0 if args.no_cli else (1 if args.quick else 2)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        real, walking = real_duration(app_for(root / "unused", 1))
        print(f"protocol: {PARTICIPANT}, days {DAYS[0]}–{DAYS[-1]}; real duration "
              + ", ".join(f"day {d} {real[d]:,.0f} s" for d in DAYS)
              + f", total {sum(real.values()):,.0f} s ({sum(real.values()) / 3600:.2f} h; "
              f"{walking:,.0f} s walking = {walking * 100:,.0f} samples at 100 Hz)")
        print(f"goal: {GOAL:,.0f}× → both days in ≤ {sum(real.values()) / GOAL:.2f} s\n")

        cli: list[Times] = []
        cli_all: list[tuple[float, float]] = []
        for r in range(cli_runs):
            folder = root / f"cli{r}"
            folder.mkdir()
            cli.append(run_cli(folder))
            (root / f"all{r}").mkdir()
            one = run_cli_all(root / f"all{r}")
            if one is not None:
                cli_all.append(one)

        run_in_process(root / "warm-up", record=False)  # imports, compiled kernel, caches
        with_rec: list[Times] = []
        without: list[Times] = []
        trial_s: list[float] = []
        for r in range(repeat):
            with_rec.append(run_in_process(root / f"rec{r}", record=True))
            with timed_trials(trial_s if r == 0 else []):
                without.append(run_in_process(root / f"norec{r}", record=False))

        if cli:
            print(f"CLI, a process per day (best of {cli_runs}), recording on:")
            total = line("  day=1, then day=2", best(cli), real)
            verdict = "meets" if sum(real.values()) / total >= GOAL else "misses"
            print(f"  → {verdict} the {GOAL:,.0f}× goal")
            if cli_all:
                wall, cpu = min(cli_all)
                print(f"  {'day=all (one process)':<26} {'':31}total {wall:5.2f} s "
                      f"(CPU {cpu:5.2f} s)  speed-up {sum(real.values()) / wall:6.0f}×")
            print()
        print(f"in-process run_session (best of {repeat}, after a warm-up day):")
        rec_total = line("  with MCAP recording", best(with_rec), real)
        none_total = line("  without recording", best(without), real)
        print(f"  recording overhead ratio (with / without): {rec_total / none_total:.2f}\n")
        median_ms = 1000.0 * statistics.median(trial_s)
        print(f"per 60-s trial (driver.run_trial, no recording; median of {len(trial_s)}): "
              f"{median_ms:.2f} ms = {median_ms / 60_000.0:.6f} of the 60 s it simulates "
              f"({60_000.0 / median_ms:,.0f}× real time)")


if __name__ == "__main__":
    main()
