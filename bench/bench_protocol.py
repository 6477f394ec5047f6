"""Speed of the paper's two-day protocol against its real duration (the 2000× goal).

The protocol is ``protocol=paper`` for one simulated participant (``+participant=S1``):
day 1 then day 2, every trial and break of :func:`hilo_protocol.day_plan.compile_day`
(≈ 950 000 samples at 100 Hz). Its real duration is the sum of the plan's step durations
(trials and breaks); a speed-up is that real duration over a wall time. Each run in a
fresh data folder; ``--runs`` alternated runs of every way (default 5), reported as
median [min–max] with the 1-minute load average at the start of each run beside it (a
shared machine: the figures move with the load, the ratios less):

1. **CLI** — ``hilo-protocol +participant=S1 day=D console=plain`` in a subprocess per
   day, as a lab runs it, with full-rate MCAP recording; the wall time includes process
   start-up (imports, loading the compiled simulator from numba's cache). The total's
   speed-up is the figure compared with the 2000× goal. Also ``day=all`` (both days in
   one process) and a process per day with ``record=false``.
2. **In-process** — the same days through :func:`hilo_protocol.engine.session.run_session`
   (the code path the CLI runs, without Hydra's command line and the console), after a
   warm-up day, with the recorder and without it (the session's ``Recorder`` replaced
   by one that records nothing).
3. **The limit** — in the in-process runs without recording, the seconds spent inside
   the compiled closed loop (:func:`hilo_protocol.sim.loop.advance_legs`) over both
   days: what the protocol would cost if nothing but the kernel ran. Every path's wall
   time is also given as a ratio to it, and the per-process start-up (a ``record=false``
   CLI day's CPU minus the same day's in-process CPU without recording) beside the CLI
   rows.
4. **Per trial** — the median time of the protocol's 60-s trials (optimisation) in the
   in-process run without recording, timed around the driver's ``run_trial``, as a
   ratio against the 60 s of walking each simulates.

    python bench/bench_protocol.py            # 5 alternated runs of each
    python bench/bench_protocol.py --runs 9
    python bench/bench_protocol.py --quick    # one run of each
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
from hilo_protocol.day_plan import compile_day
from hilo_protocol.drivers.base import DeviceDriver
from hilo_protocol.engine import session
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


def _cli(folder: Path, day: str, *extra: str
         ) -> tuple[float, float, subprocess.CompletedProcess[str]]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("HILO_")}
    start, start_cpu = time.perf_counter(), _children_cpu()
    proc = subprocess.run([*cli_command(), f"+participant={PARTICIPANT}", f"day={day}",
                           "console=plain", *extra], cwd=folder, env=env,
                          capture_output=True, text=True, check=False)
    return time.perf_counter() - start, _children_cpu() - start_cpu, proc


def run_cli(folder: Path, *extra: str) -> Times:
    """Wall and CPU seconds of each day run by the CLI in a subprocess (recording on
    unless ``extra`` says ``record=false``)."""
    wall, cpu = {}, {}
    for day in DAYS:
        wall[day], cpu[day], proc = _cli(folder, str(day), *extra)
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


@contextlib.contextmanager
def timed_kernel(seconds: list[float]) -> Iterator[None]:
    """Add the wall seconds of every call of the compiled closed loop to ``seconds[0]``."""
    from hilo_protocol.sim import loop

    original = loop.advance_legs

    def advance_legs(*args: Any) -> None:
        start = time.perf_counter()
        original(*args)
        seconds[0] += time.perf_counter() - start

    loop.advance_legs = advance_legs  # type: ignore[assignment]
    try:
        yield
    finally:
        loop.advance_legs = original  # type: ignore[assignment]


def load() -> float:
    """The 1-minute load average now."""
    return os.getloadavg()[0]


class Figures:
    """The runs of one way: total wall and CPU seconds, and the load at each start."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.wall: list[float] = []
        self.cpu: list[float] = []
        self.loads: list[float] = []

    def add(self, wall: float, cpu: float, load_at_start: float) -> None:
        """One run's figures."""
        self.wall.append(wall)
        self.cpu.append(cpu)
        self.loads.append(load_at_start)

    def add_times(self, times: Times, load_at_start: float) -> None:
        """One run's figures, from per-day times."""
        self.add(sum(times[0].values()), sum(times[1].values()), load_at_start)

    @property
    def median(self) -> float:
        """Median wall seconds."""
        return statistics.median(self.wall)

    def row(self, real: float, limit: float | None, note: str = "") -> str:
        """``name  wall median [min–max]  CPU  speed-up  × the limit  load``."""
        w = self.wall
        spread = f"[{min(w):.2f}–{max(w):.2f}]" if len(w) > 1 else ""
        versus = f"  {self.median / limit:5.1f}× the kernel" if limit else ""
        return (f"  {self.name:<34} {self.median:6.2f} s {spread:<13} CPU "
                f"{statistics.median(self.cpu):6.2f} s  speed-up {real / self.median:6,.0f}×"
                f"{versus}  load {statistics.median(self.loads):4.1f}{note}")


def best(runs: list[Times]) -> Times:
    """The run of least total wall time."""
    return min(runs, key=lambda t: sum(t[0].values()))


def main() -> None:
    """Run the benchmark and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one run of each")
    parser.add_argument("--runs", type=int, default=None,
                        help="alternated runs of each way (default 5, --quick 1)")
    parser.add_argument("--no-cli", action="store_true", help="skip the CLI subprocesses")
    args = parser.parse_args()
    runs = args.runs or (1 if args.quick else 5)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        real_days, walking = real_duration(app_for(root / "unused", 1))
        real = sum(real_days.values())
        print(f"protocol: {PARTICIPANT}, days {DAYS[0]}–{DAYS[-1]}; real duration "
              + ", ".join(f"day {d} {real_days[d]:,.0f} s" for d in DAYS)
              + f", total {real:,.0f} s ({real / 3600:.2f} h; "
              f"{walking:,.0f} s walking = {walking * 100:,.0f} samples at 100 Hz)")
        print(f"goal: {GOAL:,.0f}× → both days in ≤ {real / GOAL:.2f} s; {runs} alternated "
              f"runs of each, median [min–max], 1-min load average at each start "
              f"({os.cpu_count()} CPUs)\n")

        cli, cli_all, cli_norec = (Figures("CLI, a process per day, recording"),
                                   Figures("CLI, day=all, recording"),
                                   Figures("CLI, a process per day, record=false"))
        cli_day_cpu: list[Times] = []
        rec, norec = Figures("in-process, recording"), Figures("in-process, no recording")
        in_day_cpu: list[Times] = []
        kernel: list[float] = []
        trial_s: list[float] = []
        run_in_process(root / "warm-up", record=False)  # imports, compiled kernel, caches
        for r in range(runs):
            if not args.no_cli:
                folder = root / f"cli{r}"
                folder.mkdir()
                at = load()
                cli.add_times(run_cli(folder), at)
                (root / f"all{r}").mkdir()
                at = load()
                one = run_cli_all(root / f"all{r}")
                if one is not None:
                    cli_all.add(*one, at)
                (root / f"clinorec{r}").mkdir()
                at = load()
                times = run_cli(root / f"clinorec{r}", "record=false")
                cli_norec.add_times(times, at)
                cli_day_cpu.append(times)
            at = load()
            rec.add_times(run_in_process(root / f"rec{r}", record=True), at)
            spent = [0.0]
            at = load()
            with timed_trials(trial_s if r == 0 else []), timed_kernel(spent):
                times = run_in_process(root / f"norec{r}", record=False)
            norec.add_times(times, at)
            in_day_cpu.append(times)
            kernel.append(spent[0])

        limit = statistics.median(kernel)
        print(f"the limit: the compiled closed loop alone, both days {limit:.2f} s "
              f"[{min(kernel):.2f}–{max(kernel):.2f}] = {real / limit:,.0f}× real time\n")
        if cli.wall:
            per_day = [sum(c[1][d] for c in cli_day_cpu) / len(cli_day_cpu)
                       - sum(t[1][d] for t in in_day_cpu) / len(in_day_cpu) for d in DAYS]
            print("CLI (a process per day: start-up per process = a record=false CLI day's "
                  "CPU − the same day's in-process CPU without recording, "
                  + ", ".join(f"day {d} {s:.2f} s" for d, s in zip(DAYS, per_day, strict=True))
                  + "):")
            print(cli.row(real, limit))
            print(f"    → {'meets' if real / cli.median >= GOAL else 'misses'} the "
                  f"{GOAL:,.0f}× goal")
            if cli_all.wall:
                print(cli_all.row(real, limit))
            print(cli_norec.row(real, limit))
            print()
        print("in-process run_session (after a warm-up day):")
        print(rec.row(real, limit))
        print(norec.row(real, limit))
        print(f"  recording overhead ratio (with / without, medians): "
              f"{rec.median / norec.median:.2f}\n")
        median_ms = 1000.0 * statistics.median(trial_s)
        print(f"per 60-s trial (driver.run_trial, no recording; median of {len(trial_s)}): "
              f"{median_ms:.2f} ms = {median_ms / 60_000.0:.6f} of the 60 s it simulates "
              f"({60_000.0 / median_ms:,.0f}× real time)")


if __name__ == "__main__":
    main()
