"""Recording overhead: the same simulated trials with and without the MCAP recorder.

Runs the paper's two-day protocol (every trial step of ``compile_day`` for days 1 and 2,
about 950 000 samples at 100 Hz) through the simulator — the ``sim`` device driver if it
is installed, else :class:`hilo_protocol.sim.trial.TrialSimulation` in 1-s blocks — once
without recording and once with a :class:`Recorder` observing every block and event, in
the same process, and prints the ratio. It then writes the captured blocks again with
each sample encoding and compression, to show what each costs per sample.

    python bench/bench_recording.py            # the whole two-day protocol
    python bench/bench_recording.py --quick    # 20 trials of 60 s
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from hilo_protocol.clock import SimulatedClock
from hilo_protocol.config.schema import ProtocolConfig
from hilo_protocol.controller import ControllerSettings
from hilo_protocol.drivers.base import DeviceContext, DeviceLimits, SampleBlock, TrialCommand
from hilo_protocol.engine.plan import DayPlan, Step, compile_day
from hilo_protocol.recording import Recorder
from hilo_protocol.reference_path import ReferencePath, path_from_fourier
from hilo_protocol.storage.events import EventName

NORMATIVE = {  # conf/path/normative.yaml
    "hip": {"a0": 18.45, "a": [20.87, -3.14, -0.10, -0.10, -0.27],
            "b": [-3.19, -1.54, 1.62, -0.09, 0.27]},
    "knee": {"a0": 22.87, "a": [-1.91, -13.63, -0.70, -0.87, -0.54],
             "b": [-18.75, 7.00, 4.31, 0.63, 0.73]},
}
CONTROLLER = ControllerSettings(dead_band_rad=float(np.radians(1.0)), critical_damping=10.0,
                                torque_limit=40.0)
Simulate = Callable[[Step, np.ndarray, Callable[[SampleBlock], None]], None]


def trial_steps(days: int, limit: int | None) -> list[tuple[DayPlan, Step]]:
    """The trial steps of the paper protocol's first ``days`` days (the first ``limit``)."""
    protocol = ProtocolConfig(name="bench")
    out = []
    for day in range(1, days + 1):
        plan = compile_day(protocol, "S1", day, 7)
        out += [(plan, s) for s in plan.steps if s.is_trial]
    if limit is not None:
        out = [(p, s.__class__(**{**s.__dict__, "duration_s": 60.0})) for p, s in out[:limit]]
    return out


def simulator(path: ReferencePath) -> tuple[str, Simulate]:
    """The sim driver if it exists, else the trial simulation it is built on."""
    from hilo_protocol.drivers import create_driver
    from hilo_protocol.errors import UserError

    context = DeviceContext(
        participant_id="S1", participant_seed=1, trained_leg="left", reference_path=path,
        controller=CONTROLLER, limits=DeviceLimits(400.0, 40.0), rate_hz=100.0,
        clock=SimulatedClock())
    try:
        driver = create_driver("sim", context)
    except UserError as exc:
        print(f"({exc}; using the trial simulation directly)")
    else:
        driver.start_day(1, None)

        def run_driver(step: Step, k: np.ndarray, on_block: Callable[[SampleBlock], None]
                       ) -> None:
            driver.run_trial(TrialCommand(step.id, step.duration_s, k, True, 7), on_block)

        return "drivers.sim", run_driver
    from hilo_protocol.sim import PathTables, SimState, TrialSimulation, draw_participant

    tables, person = PathTables(path), draw_participant(1)

    def run_sim(step: Step, k: np.ndarray, on_block: Callable[[SampleBlock], None]) -> None:
        sim = TrialSimulation(person, tables, CONTROLLER, 40.0, 100.0, 0, k, True,
                              step.duration_s, 7, SimState())
        while sim.done < sim.n:
            on_block(sim.advance(100))

    return "sim.trial.TrialSimulation, 100-sample blocks", run_sim


def events(step: Step, k: np.ndarray, n: int, seq: int) -> Iterator[dict]:
    """A trial's start and completion events, shaped like the engine's."""
    yield {"seq": seq, "event": EventName.trial_started, "time": "", "step": step.id,
           "day": step.day, "phase": str(step.phase), "attempt": 1, "stiffness": k.tolist()}
    yield {"seq": seq + 1, "event": EventName.trial_completed, "time": "", "step": step.id,
           "day": step.day, "phase": str(step.phase), "attempt": 1, "status": "completed",
           "trained_stiffness": k[0].tolist(), "stiffness": k.tolist(),
           "damping": (10 * np.sqrt(k)).tolist(),
           "cost": {"total": 1.0, "effort": 0.5, "tracking": 0.4, "stiffness": 0.1},
           "n_samples": n, "discard_s": step.discard_s, "device_state": {}}


def new_recorder(folder: Path, plan: DayPlan, **options: object) -> Recorder:
    """A recorder on a fresh file of ``folder``."""
    return Recorder(folder / "bench.mcap", config_yaml="bench: true\n", plan=plan,
                    participant="S1", study="bench", day=plan.day, **options)  # type: ignore[arg-type]


def run(steps: list[tuple[DayPlan, Step]], simulate: Simulate, recorder: Recorder | None,
        capture: list[tuple[Step, list[SampleBlock]]] | None = None
        ) -> tuple[float, int, float]:
    """Simulate every step, recording it as the engine would if ``recorder``; wall
    seconds, samples and CPU seconds (less disturbed by other processes)."""
    rng = np.random.default_rng(0)
    total, seq = 0, 1
    t0, c0 = time.perf_counter(), time.process_time()
    for _, step in steps:
        k = np.full((2, 2), 50.0)
        k[0] = rng.uniform(0, 400, 2)
        blocks: list[SampleBlock] = []
        if recorder is None:
            simulate(step, k, blocks.append)
        else:
            recorder.on_event(next(events(step, k, 0, seq)))

            def on_block(block: SampleBlock, step: Step = step,
                         blocks: list[SampleBlock] = blocks) -> None:
                blocks.append(block)
                recorder.on_samples(step, block)

            simulate(step, k, on_block)
            recorder.on_event(list(events(step, k, sum(len(b) for b in blocks), seq))[1])
        total += sum(len(b) for b in blocks)
        seq += 2
        if capture is not None:
            capture.append((step, blocks))
    if recorder is not None:
        recorder.close()
    return time.perf_counter() - t0, total, time.process_time() - c0


def replay(plan: DayPlan, captured: list[tuple[Step, list[SampleBlock]]], folder: Path,
           **options: object) -> tuple[float, int]:
    """Record already simulated blocks only; seconds taken and file size."""
    recorder = new_recorder(folder, plan, **options)
    t0 = time.perf_counter()
    seq = 1
    for step, blocks in captured:
        k = np.full((2, 2), 50.0)
        start, end = events(step, k, sum(len(b) for b in blocks), seq)
        recorder.on_event(start)
        for b in blocks:
            recorder.on_samples(step, b)
        recorder.on_event(end)
        seq += 2
    recorder.close()
    return time.perf_counter() - t0, recorder.path.stat().st_size


def main() -> None:
    """Run the benchmark and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="20 trials of 60 s")
    parser.add_argument("--days", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=3, help="alternated runs of each")
    args = parser.parse_args()
    steps = trial_steps(args.days, 20 if args.quick else None)
    name, simulate = simulator(path_from_fourier(NORMATIVE, 1000))
    plan = steps[0][0]
    print(f"simulator: {name}; {len(steps)} trials")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        captured: list[tuple[Step, list[SampleBlock]]] = []
        run(steps[:2], simulate, None)  # warm-up
        without, with_ = [], []
        for r in range(args.repeat):  # alternate, keep the best of each
            wall, n, cpu = run(steps, simulate, None, captured if r == 0 else None)
            without.append((wall, cpu))
            wall, _, cpu = run(steps, simulate, new_recorder(folder / f"run{r}", plan))
            with_.append((wall, cpu))
        print(f"samples: {n}; best of {args.repeat} alternated runs each")
        for k, clock in enumerate(("wall", "CPU")):
            sim_s = min(t[k] for t in without)
            rec_s = min(t[k] for t in with_)
            print(f"{clock:>4}: simulation {sim_s:6.2f} s ({sim_s / n * 1e6:.2f} µs/sample), "
                  f"with recording {rec_s:6.2f} s ({rec_s / n * 1e6:.2f} µs/sample); "
                  f"recording {(rec_s - sim_s) / n * 1e6:.2f} µs/sample; "
                  f"overhead ratio {rec_s / sim_s:.3f}")
        sim_s = min(t[0] for t in without)
        print("\nrecording alone (the same blocks replayed), by encoding and compression:")
        print(f"{'encoding':<9} {'compression':<11} {'µs/sample':>9} {'ratio to sim':>12} "
              f"{'bytes/sample':>12}")
        for encoding in ("base64", "numbers"):
            for compression in ("zstd", "lz4", "none"):
                sub = folder / f"{encoding}-{compression}"
                seconds, size = replay(plan, captured, sub, sample_encoding=encoding,
                                       compression=compression)
                print(f"{encoding:<9} {compression:<11} {seconds / n * 1e6:9.2f} "
                      f"{seconds / sim_s:12.3f} {size / n:12.1f}")
        some = captured[:8]
        m = sum(len(b) for _, bl in some for b in bl)
        print(f"\nmessage granularity (base64, lz4; first {len(some)} trials, {m} samples):")
        for span in (0.01, 0.1, 1.0):
            seconds, _ = replay(plan, some, folder / f"span{span}", message_span_s=span)
            print(f"  {span:5.2f} s of samples per message: {seconds / m * 1e6:6.2f} µs/sample")


if __name__ == "__main__":
    main()
