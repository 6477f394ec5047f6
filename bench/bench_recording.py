"""Recording overhead: the same simulated trials with and without the MCAP recorder.

Runs the paper's two-day protocol (every trial step of ``compile_day`` for days 1 and 2,
about 950 000 samples at 100 Hz) through the simulator — the ``sim`` device driver if it
is installed, else :class:`hilo_protocol.sim.trial.TrialSimulation` in 1-s blocks — once
without recording and once with a :class:`Recorder` observing every block and event, in
the same process, and prints the ratio. It then writes the captured blocks again with
each compression and chunk span, and finally with each way of writing the samples that
was considered for ``/joint_samples`` (a message per sample, docs/recordings.md "Speed"):
the format-1 baseline (base64 blocks of 1 s, the release before's encoder copied here),
CDR laid out by numpy (the recorder's), CDR or JSON through the mcap library's
``Writer.add_message``, and CDR or JSON through the Foxglove SDK's MCAP writer
(``foxglove-sdk``, measured only if it is installed).

    python bench/bench_recording.py            # the whole two-day protocol
    python bench/bench_recording.py --quick    # 20 trials of 60 s
"""

from __future__ import annotations

import argparse
import binascii
import json
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from hilo_protocol.clock import SimulatedClock
from hilo_protocol.config.schema import ProtocolConfig
from hilo_protocol.controller import ControllerSettings
from hilo_protocol.core_types import SampleBlock, TrialCommand
from hilo_protocol.day_plan import DayPlan, Step, compile_day
from hilo_protocol.device_context import DeviceContext, DeviceLimits
from hilo_protocol.recording import Recorder, bulk, joint_sample
from hilo_protocol.recording.bulk import BulkWriter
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


# -- ways of writing the samples (the choice of /joint_samples) ------------------------------
Blocks = list[tuple[Step, list[SampleBlock]]]
_COLUMNS = [f',"{c}":"'.encode() for c in (
    "time_s", "phase", *(f"{q}_{leg}_{j}" for q in ("angle", "reference", "tracking_error",
                                                    "torque")
                         for leg in ("left", "right") for j in ("hip", "knee")))]
_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def _format1_message(block: SampleBlock, header: dict) -> bytes:
    """A ``/joints`` block of format 1, base64 columns (the release before's encoder)."""
    n = len(block)
    rows = np.empty((18, n), dtype="<f8")
    rows[0], rows[1] = block.time_s, block.phase
    for q, quantity in enumerate(("angle", "reference", "tracking_error", "torque")):
        rows[2 + 4 * q: 6 + 4 * q] = np.asarray(getattr(block, quantity)).reshape(n, 4).T
    parts = [_ENCODER.encode({**header, "n": n, "encoding": "base64"}).encode()[:-1]]
    for i, key in enumerate(_COLUMNS):
        parts += (key, binascii.b2a_base64(rows[i], newline=False), b'"')
    parts.append(b"}")
    return b"".join(parts)


def _sample_rows(block: SampleBlock, k: np.ndarray) -> list[list[float]]:
    n = len(block)
    return np.concatenate([block.time_s[:, None], block.phase[:, None],
                           *(np.asarray(getattr(block, q)).reshape(n, 4) for q in (
                               "angle", "reference", "tracking_error", "torque")),
                           np.tile(k.reshape(1, 4), (n, 1))], axis=1).tolist()


def _json_sample(row: list[float], step: str) -> bytes:
    d = {f: (v if v == v else None) for f, v in zip(joint_sample.FLOAT_FIELDS, row,
                                                     strict=True)}
    return _ENCODER.encode({**d, "attempt": 1, "step": step}).encode()


def _mcap(path: Path, schema: tuple[str, str, bytes], encoding: str, write: Callable) -> None:
    from mcap.writer import CompressionType

    with open(path, "wb") as fh:
        writer = BulkWriter(fh, compression=CompressionType.LZ4, chunk_size=64 << 20)
        writer.start()
        channel = writer.register_channel("/s", encoding, writer.register_schema(*schema))
        write(writer, channel)
        writer.finish()


def strategy_format1(path: Path, captured: Blocks) -> None:
    def write(writer: BulkWriter, channel: int) -> None:
        for step, blocks in captured:
            for i, b in enumerate(blocks):
                t = int(b.time_s[0] * 1e9)
                writer.add_message(channel, t, _format1_message(
                    b, {"step": step.id, "attempt": 1, "block": i, "t0_ns": 0}), t)
                writer.flush()
    _mcap(path, ("hilo.JointSamples", "jsonschema", b"{}"), "json", write)


_CDR = (joint_sample.SCHEMA_NAME, "ros2msg", joint_sample.DEFINITION.encode())


def strategy_cdr_numpy(path: Path, captured: Blocks) -> None:
    def write(writer: BulkWriter, channel: int) -> None:
        k = np.full((2, 2), 50.0)
        for step, blocks in captured:
            for b in blocks:
                writer.add_messages(channel, np.round(b.time_s * 1e9).astype(np.int64),
                                    joint_sample.encode_block(b, step.id, 1, k))
    _mcap(path, _CDR, "cdr", write)


def strategy_cdr_mcap(path: Path, captured: Blocks) -> None:
    def write(writer: BulkWriter, channel: int) -> None:
        k = np.full((2, 2), 50.0)
        for step, blocks in captured:
            for b in blocks:
                rows = joint_sample.encode_block(b, step.id, 1, k)
                for t, row in zip((b.time_s * 1e9).astype(np.int64).tolist(), rows,
                                  strict=True):
                    writer.add_message(channel, t, row.tobytes(), t)
                writer.flush()
    _mcap(path, _CDR, "cdr", write)


def strategy_json_mcap(path: Path, captured: Blocks) -> None:
    def write(writer: BulkWriter, channel: int) -> None:
        k = np.full((2, 2), 50.0)
        for step, blocks in captured:
            for b in blocks:
                for row in _sample_rows(b, k):
                    t = int(row[0] * 1e9)
                    writer.add_message(channel, t, _json_sample(row, step.id), t)
                writer.flush()
    _mcap(path, ("hilo.JointSample", "jsonschema", b"{}"), "json", write)


def _sdk(path: Path, schema: tuple[str, str, bytes], encoding: str, write: Callable) -> None:
    import foxglove

    context = foxglove.Context()
    writer = foxglove.open_mcap(str(path), allow_overwrite=True, context=context)
    channel = foxglove.Channel("/s", message_encoding=encoding, context=context,
                               schema=foxglove.Schema(name=schema[0], encoding=schema[1],
                                                      data=schema[2]))
    write(channel)
    writer.close()


def strategy_cdr_sdk(path: Path, captured: Blocks) -> None:
    def write(channel: object) -> None:
        k = np.full((2, 2), 50.0)
        for step, blocks in captured:
            for b in blocks:
                rows = joint_sample.encode_block(b, step.id, 1, k)
                for t, row in zip((b.time_s * 1e9).astype(np.int64).tolist(), rows,
                                  strict=True):
                    channel.log(row.tobytes(), log_time=t)  # type: ignore[attr-defined]
    _sdk(path, _CDR, "cdr", write)


def strategy_json_sdk(path: Path, captured: Blocks) -> None:
    def write(channel: object) -> None:
        k = np.full((2, 2), 50.0)
        for step, blocks in captured:
            for b in blocks:
                for row in _sample_rows(b, k):
                    channel.log(_json_sample(row, step.id),  # type: ignore[attr-defined]
                                log_time=int(row[0] * 1e9))
    _sdk(path, ("hilo.JointSample", "jsonschema", b"{}"), "json", write)


STRATEGIES: list[tuple[str, Callable[[Path, Blocks], None]]] = [
    ("format 1: base64 blocks of 1 s (baseline)", strategy_format1),
    ("CDR a message per sample, numpy chunks (ours)", strategy_cdr_numpy),
    ("CDR a message per sample, mcap add_message", strategy_cdr_mcap),
    ("JSON a message per sample, mcap add_message", strategy_json_mcap),
    ("CDR a message per sample, foxglove-sdk", strategy_cdr_sdk),
    ("JSON a message per sample, foxglove-sdk", strategy_json_sdk),
]


def compare_strategies(captured: Blocks, folder: Path, sim_us: float, repeat: int) -> None:
    """Print what each way of writing the samples costs, best of ``repeat`` (alternated)."""
    try:
        import foxglove  # noqa: F401
    except ImportError:
        chosen = [s for s in STRATEGIES if "sdk" not in s[0]]
        print("(foxglove-sdk is not installed: its two rows are left out)")
    else:
        chosen = STRATEGIES
    m = sum(len(b) for _, bl in captured for b in bl)
    best: dict[str, float] = {}
    sizes: dict[str, int] = {}
    for r in range(repeat):
        for name, write in chosen:
            if r and "JSON" in name:
                continue  # tens of µs a sample: once is enough
            path = folder / f"strategy{len(best)}-{r}.mcap"
            start = time.perf_counter()
            write(path, captured)
            seconds = time.perf_counter() - start
            best[name] = min(best.get(name, seconds), seconds)
            sizes[name] = path.stat().st_size
            path.unlink()
    base = best[STRATEGIES[0][0]]
    print(f"\nwriting the samples of {len(captured)} trials ({m} samples), lz4, best of "
          f"{repeat} alternated (JSON once):")
    print(f"{'':<48} {'µs/sample':>9} {'to format 1':>11} {'to sim':>7} {'bytes/sample':>12}")
    for name, _ in chosen:
        us = best[name] / m * 1e6
        print(f"{name:<48} {us:9.2f} {best[name] / base:11.2f} {us / sim_us:7.2f} "
              f"{sizes[name] / m:12.1f}")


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
        print("\nrecording alone (the same blocks replayed), by compression:")
        print(f"{'compression':<11} {'µs/sample':>9} {'ratio to sim':>12} {'bytes/sample':>12}")
        for compression in ("zstd", "lz4", "none"):
            seconds, size = replay(plan, captured, folder / compression,
                                   compression=compression)
            print(f"{compression:<11} {seconds / n * 1e6:9.2f} {seconds / sim_s:12.3f} "
                  f"{size / n:12.1f}")
        original_level = bulk.LZ4_LEVEL
        bulk.LZ4_LEVEL = 0
        try:
            seconds, size = replay(plan, captured, folder / "lz4-level0", compression="lz4")
        finally:
            bulk.LZ4_LEVEL = original_level
        print(f"{'lz4 lvl 0':<11} {seconds / n * 1e6:9.2f} {seconds / sim_s:12.3f} "
              f"{size / n:12.1f}   (lz4's default level; the recorder uses "
              f"{original_level})")
        some = captured[:8]
        m = sum(len(b) for _, bl in some for b in bl)
        print(f"\nchunk span (lz4; first {len(some)} trials, {m} samples):")
        base = None
        for span in (1.0, 0.1, 0.01):  # pace_s=0: a chunk per span at any speed
            seconds, _ = replay(plan, some, folder / f"span{span}", message_span_s=span,
                                pace_s=0.0)
            base = base or seconds
            print(f"  {span:5.2f} s of samples per chunk: {seconds / m * 1e6:6.2f} µs/sample"
                  f" ({seconds / base:.3f}× the 1-s chunks)")
        seconds, _ = replay(plan, some, folder / "paced", pace_s=0.5)
        print(f"  paced (the default; this replay is faster than real time, so a chunk per "
              f"60 s or per attempt): {seconds / m * 1e6:6.2f} µs/sample "
              f"({seconds / base:.3f}×)")
        compare_strategies(some, folder, sim_s / n * 1e6, args.repeat)


if __name__ == "__main__":
    main()
