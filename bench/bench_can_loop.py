"""The CAN host loop at 100 Hz in real time over python-can's virtual bus.

    /work/venv/bin/python bench/bench_can_loop.py            # 60 s, as in the issue
    /work/venv/bin/python bench/bench_can_loop.py --seconds 10 --rate 1000
    /work/venv/bin/python bench/bench_can_loop.py --seconds 10 --load saturated

One trial of ``--seconds`` against the simulated firmware (the virtual participant walks,
stiffness 200 Nm/rad on the trained leg). Reported, as p50 / p99 / max:

* period jitter — |interval between consecutive samples' first joint-state frame − 1/rate|,
  at the host;
* sensor-to-command latency at the host — last joint-state frame of a sample received →
  its torque commands sent;
* the same latency on the bus, as a bus logger sees it — first joint-state frame of a
  sample on the bus → the last torque command answering it (a monitor node's timestamps);
* missed deadlines (commands later than one period), lost, incomplete and late frames.

The baseline, measured in the same run, is a bare thread paced the same way (deadlines on
``perf_counter``, waiting in a virtual bus's ``recv``) doing nothing else: the jitter the
machine and Python give any 100 Hz loop. Ratios are against it. Lock-step throughput (how
much faster than real time the same loop runs unpaced) closes the report, with its
watchdog trips (always none: in lock-step the timeouts count device periods).

With ``--load both`` (the default) everything runs twice, side by side: on the machine as
it is, then with every core saturated by bench/load.py (2 × cores busy processes). These
are the figures the tests no longer assert (missed deadlines, jitter, lateness: a busy
machine moves them, and they are measurements, not pass/fail); the shipped timeouts'
trips under load are reported here too.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hilo_protocol.drivers.can.driver import CanExoskeleton
from tests.can_helpers import can_context, command


def stats(ms: np.ndarray) -> tuple[float, float, float]:
    """p50, p99, max of an array in milliseconds."""
    if ms.size == 0:
        return (float("nan"),) * 3  # type: ignore[return-value]
    return (float(np.percentile(ms, 50)), float(np.percentile(ms, 99)), float(ms.max()))


def baseline_jitter(seconds: float, rate: float) -> np.ndarray:
    """|period − 1/rate| in ms of a bare loop paced like the firmware's, in a thread."""
    bus = can.Bus(interface="virtual", channel="hilo-bench-baseline")
    period = 1.0 / rate
    ticks: list[float] = []

    def run() -> None:
        next_tick = time.perf_counter() + period
        end = next_tick + seconds
        while (now := time.perf_counter()) < end:
            bus.recv(max(next_tick - now, 0.0))
            if time.perf_counter() >= next_tick:
                ticks.append(time.perf_counter())
                next_tick += period

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    bus.shutdown()
    return np.abs(np.diff(ticks) - period) * 1e3


class BusLogger:
    """A monitor node: every frame on the channel with the bus's timestamp."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.frames: list[tuple[float, int, bytes]] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None:
                self.frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))

    def close(self) -> None:
        self._stop.set()
        self.thread.join()
        self.bus.shutdown()


def bus_latency(driver: CanExoskeleton, frames: list[tuple[float, int, bytes]]) -> np.ndarray:
    """Per sample: first joint-state frame on the bus → last torque command answering it.

    Counters wrap (every 256 samples), so a sample's record closes when its counter's
    joint states come round again.
    """
    layout = driver.layout
    states, commands = set(layout.joint_state.frame_ids), set(layout.torque_command.frame_ids)
    first: dict[int, float] = {}
    answered: dict[int, float] = {}
    out: list[float] = []
    for stamp, fid, data in frames:
        if fid in states:
            c = int(layout.joint_state.decode(data)["counter"])
            if c in first and stamp - first[c] > 0.5:  # the counter came round again
                if c in answered:
                    out.append(answered.pop(c) - first[c])
                del first[c]
            first.setdefault(c, stamp)
        elif fid in commands:
            f = layout.torque_command.decode(data)
            c = int(f["counter"])
            if f["enable"] and c in first:
                answered[c] = stamp
    out += [answered[c] - first[c] for c in answered if c in first]
    return np.asarray(out) * 1e3


def load_generator() -> Any:
    """bench/load.py (imported by path: bench/ is not a package)."""
    spec = importlib.util.spec_from_file_location("hilo_bench_load",
                                                  Path(__file__).with_name("load.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def real_time_run(rate: float, seconds: float) -> dict[str, Any]:
    """One real-time trial with the shipped timeouts: its figures, and the faults."""
    ctx = can_context(realtime=True, rate_hz=rate)
    logger = BusLogger(ctx.options["channel"])
    driver = CanExoskeleton(ctx)
    driver.start_day(1, None)
    started = time.perf_counter()
    result = driver.run_trial(command(seconds, k=200.0), lambda block: None)
    wall = time.perf_counter() - started
    logger.close()
    on_bus = stats(bus_latency(driver, logger.frames))
    trips = [str(f) for f in driver.safety.history]
    driver.close()
    return {"result": result, "wall": wall, "on_bus": on_bus, "trips": trips}


def lockstep_run(rate: float, seconds: float) -> dict[str, Any]:
    """One lock-step trial: its speed against real time, and the faults (none, ever)."""
    lock = CanExoskeleton(can_context(rate_hz=rate))
    lock.start_day(1, None)
    started = time.perf_counter()
    result = lock.run_trial(command(seconds, k=200.0))
    wall = time.perf_counter() - started
    trips = [str(f) for f in lock.safety.history]
    lock.close()
    return {"result": result, "wall": wall, "trips": trips}


def report(name: str, run: dict[str, Any], base: tuple[float, float, float]) -> None:
    """The figures of one real-time run."""
    result, d = run["result"], run["result"].diagnostics
    print(f"\n[{name}] {d['ticks']} samples in {run['wall']:.1f} s, "
          f"completed={result.completed}"
          f"{'' if result.fault is None else ' fault=' + result.fault}")
    print(f"{'(ms)':34s}{'p50':>8s}{'p99':>8s}{'max':>8s}")
    nan = (float("nan"),) * 3
    rows = [("period jitter, host", tuple(d["jitter_ms"][k] for k in ("p50", "p99", "max"))
             if "jitter_ms" in d else nan),
            ("  baseline: bare loop, same pacing", base),
            ("sensor-to-command latency, host", tuple(d["latency_ms"][k] for k in
                                                      ("p50", "p99", "max"))
             if "latency_ms" in d else nan),
            ("sensor-to-command latency, on bus", run["on_bus"])]
    for label, (p50, p99, mx) in rows:
        print(f"{label:34s}{p50:8.3f}{p99:8.3f}{mx:8.3f}")
    ratio = [a / b if b > 0 else float("nan") for a, b in zip(rows[0][1], base, strict=True)]
    print(f"jitter / baseline: p50 ×{ratio[0]:.2f}, p99 ×{ratio[1]:.2f}, max ×{ratio[2]:.2f}")
    print(f"missed deadlines {d['missed_deadlines']} of {d['ticks']}; lost ticks "
          f"{d['lost_ticks']}, incomplete {d['incomplete_ticks']}, late frames "
          f"{d['late_frames']}, duplicates {d['duplicate_frames']}")
    print(f"watchdog and timeout trips: {len(run['trips'])}"
          + "".join(f"\n  {t}" for t in run["trips"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--baseline-seconds", type=float, default=20.0)
    parser.add_argument("--load", choices=("idle", "saturated", "both"), default="both",
                        help="run on the machine as it is, with every core saturated by "
                        "bench/load.py, or both, side by side")
    args = parser.parse_args()
    rate = args.rate
    conditions = ["idle", "saturated"] if args.load == "both" else [args.load]
    load = load_generator()
    for condition in conditions:
        saturated = condition == "saturated"
        what = f" (every core saturated: {load.default_workers()} busy processes)" \
            if saturated else " (the machine as it is)"
        with load.saturate() if saturated else contextlib.nullcontext():
            print(f"\n== {condition}{what}", flush=True)
            print(f"baseline: a bare {rate:g} Hz loop for {args.baseline_seconds:g} s ...",
                  flush=True)
            base = stats(baseline_jitter(args.baseline_seconds, rate))
            print(f"CAN host loop: {rate:g} Hz real time over the virtual bus for "
                  f"{args.seconds:g} s ...", flush=True)
            report(f"real time, {condition}", real_time_run(rate, args.seconds), base)
            device_s = min(args.seconds, 20.0)
            lock = lockstep_run(rate, device_s)
            print(f"lock-step, {condition}: {device_s:g} s of device time in "
                  f"{lock['wall']:.2f} s — ×{device_s / lock['wall']:.1f} real time "
                  f"({lock['result'].diagnostics['ticks']} samples, "
                  f"completed={lock['result'].completed}, "
                  f"watchdog and timeout trips: {len(lock['trips'])})")


if __name__ == "__main__":
    main()
