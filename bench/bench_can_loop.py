"""The CAN host loop at 100 Hz in real time: its own process, real-time vs normal scheduling.

    python bench/bench_can_loop.py                  # 600 s a side, as in issue 14
    python bench/bench_can_loop.py --seconds 90     # shorter
    python bench/bench_can_loop.py --mode thread --seconds 10 --load both   # the old loop

**``--mode session``** (the default): while bench/load.py saturates every core (2 × cores
busy processes), a whole ``protocol=quick`` day over CAN in real time through the real
CLI — the host loop in its own process (``device.options.isolation``, docs/can.md §10),
the simulated firmware in another (real-time pacing), the console (``console=plain``),
the feedback page with one headless client reading its event stream, and MCAP recording
— twice, side by side: with real-time scheduling (``device.options.rt_priority=80``)
and with normal scheduling (``rt_priority=0``); the simulated device keeps SCHED_FIFO
in both (it plays the hardware). Its ``--seconds`` are spread over the day's 20 trials;
a session a fault ends is rerun, as a lab would, until the day completes. From the
journal (every trial's diagnostics), as p50 (median trial) / p99 (median trial) / p99
(worst trial) / max:

* lateness — a joint-state frame on the bus → the loop has it;
* sensor→command latency — a sample's first joint-state frame on the bus → its torque
  commands sent (and, at the host, its last frame received → commands sent);
* missed deadlines (commands later than one period), samples dropped on their way to
  the engine, and watchdog/timeout trips (the sessions a fault ended, by fault kind).

Beside them, the machine's own floor measured in the same run under the same load: a
bare paced 100 Hz loop in a process of its own, with and without SCHED_FIFO.

**``--mode thread``**: the host loop as a thread of the bench's process (the in-process
driver, lock-step's default), on the virtual bus:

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

With ``--load both`` (thread mode's default) everything runs twice, side by side: on
the machine as it is, then with every core saturated by bench/load.py. These are the
figures the tests no longer assert (missed deadlines, jitter, lateness: a busy machine
moves them, and they are measurements, not pass/fail); the shipped timeouts' trips under
load are reported here too.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hilo_protocol.drivers.can.driver import CanExoskeleton
from hilo_protocol.drivers.safety import FaultKind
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


# -- session mode: the whole CLI, the loop in its own process -----------------------------
BARE_LOOP = """
import gc, os, select, sys, time
if int(sys.argv[1]):
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[1])))
    except PermissionError:
        print("refused", flush=True)
gc.disable()
period, end = 1.0 / float(sys.argv[2]), time.perf_counter() + float(sys.argv[3])
nxt, late = time.perf_counter() + period, []
while nxt < end:
    while (now := time.perf_counter()) < nxt:
        select.select([], [], [], nxt - now)
    late.append(time.perf_counter() - nxt)
    nxt += period
print(" ".join(f"{x * 1e3:.4f}" for x in late))
"""


def bare_loop(priority: int, rate: float, seconds: float) -> tuple[float, float, float]:
    """p50/p99/max lateness (ms) of a bare paced loop in a process of its own."""
    out = subprocess.run([sys.executable, "-c", BARE_LOOP, str(priority), str(rate),
                          str(seconds)], capture_output=True, text=True, check=True).stdout
    values = out.split()
    if values and values[0] == "refused":
        values = values[1:]
    return stats(np.array([float(v) for v in values]))


def cli() -> list[str]:
    """The installed console script beside this Python, else ``-m hilo_protocol``."""
    script = Path(sys.executable).with_name("hilo-protocol")
    return [str(script)] if script.exists() else [sys.executable, "-m", "hilo_protocol"]


def feedback_client(stderr_lines: list[str], stop: threading.Event, counts: dict[str, int]
                    ) -> None:
    """One headless client of the feedback page: reads its event stream until it ends."""
    url = None
    while url is None and not stop.is_set():
        for line in list(stderr_lines):
            m = re.search(r"feedback page: (http://\S+?)/? ", line)
            if m:
                url = m.group(1)
        time.sleep(0.1)
    while url is not None and not stop.is_set():
        try:
            with urllib.request.urlopen(f"{url}/events", timeout=5) as stream:
                for raw in stream:
                    if raw.startswith(b"event:"):
                        counts["events"] += 1
                    if stop.is_set():
                        return
        except OSError:
            time.sleep(0.2)


#: Sessions a side at most (each device fault ends one; the next resumes the day).
MAX_RERUNS = 20


def session_run(priority: int, seconds: float, rate: float) -> dict[str, Any]:
    """One ``protocol=quick`` day in real time over CAN; the journal's trial figures."""
    trial_s = max(round(seconds / 20.0, 1), 3.0)
    discard_s = min(1.0, trial_s / 3)
    args = ["+participant=S1", "device=exo_h3", "realtime=true", "protocol=quick",
            "console=plain", "record=true", "feedback.enabled=true", "feedback.port=0",
            f"device.rate_hz={rate:g}", f"device.options.rt_priority={priority}",
            f"protocol.familiarisation.duration_s={trial_s}",
            "protocol.familiarisation.break_after_s=1", "protocol.optimisation.break_s=1",
            *(f"protocol.{p}.trial_s={trial_s}" for p in ("optimisation", "validation",
                                                          "final")),
            *(f"protocol.{p}.discard_s={discard_s}" for p in ("optimisation", "validation",
                                                            "final"))]
    runs, events, feedback, tail = 0, [], 0, ""
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="hilo-bench-can-") as tmp:
        env = {k: v for k, v in os.environ.items() if not k.startswith("HILO_")}
        code = 3
        while code == 3 and runs < MAX_RERUNS:  # a device fault: rerun to resume, as a lab
            runs += 1
            proc = subprocess.Popen([*cli(), *args], cwd=tmp, env=env, text=True,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            lines: list[str] = []
            stop = threading.Event()
            counts = {"events": 0}
            client = threading.Thread(target=feedback_client, args=(lines, stop, counts),
                                      daemon=True)
            client.start()
            assert proc.stderr is not None
            for line in proc.stderr:
                lines.append(line)
            code = proc.wait()
            stop.set()
            feedback += counts["events"]
            tail = "".join(lines[-12:])
        wall = time.perf_counter() - started
        journal = Path(tmp) / "data" / "quick" / "S1" / "journal.jsonl"
        events = [json.loads(x) for x in journal.read_text().splitlines() if x.strip()] \
            if journal.exists() else []
    trials = [e for e in events if e["event"] in ("trial_completed", "trial_aborted")]
    notices = [e for e in events if e["event"] == "realtime_refused"]
    interrupted = [e["reason"] for e in events if e["event"] == "session_interrupted"]
    return {"interrupted": interrupted, "code": code, "wall": wall, "trials": trials,
            "notices": notices, "runs": runs, "feedback_events": feedback, "trial_s": trial_s,
            "stderr": tail}


def _across(trials: list[dict[str, Any]], key: str) -> tuple[float, ...]:
    """p50 of the median trial, p99 of the median trial and of the worst, max of all (ms)."""
    d = [t["diagnostics"][key] for t in trials if key in t.get("diagnostics", {})]
    if not d:
        return (float("nan"),) * 4
    return (float(np.median([x["p50"] for x in d])), float(np.median([x["p99"] for x in d])),
            max(x["p99"] for x in d), max(x["max"] for x in d))


def session_mode(args: argparse.Namespace, load: Any) -> None:
    """Real-time and normal scheduling side by side on a saturated machine."""
    sides = [("real-time (SCHED_FIFO 80)", 80), ("normal scheduling", 0)]
    print(f"== the host loop in its own process, {args.rate:g} Hz over CAN, "
          f"{args.seconds:g} s of trials a side (protocol=quick, 20 trials), console + "
          "feedback page (1 client) + MCAP recording; every core saturated by "
          f"{load.default_workers()} busy processes (bench/load.py)", flush=True)
    results = {}
    with load.saturate(seconds=min(3 * args.seconds + 600, 3600)):
        for name, priority in sides:
            print(f"  bare {args.rate:g} Hz loop, {name} ...", flush=True)
            base = bare_loop(priority, args.rate, min(args.seconds, 60.0))
            print(f"  the day, {name} ...", flush=True)
            results[name] = (base, session_run(priority, args.seconds, args.rate))
    print()
    width = 34
    print(f"{'':46s}" + "".join(f"{n:>{width}s}" for n, _ in sides))

    def row(label: str, values: list[str]) -> None:
        print(f"{label:46s}" + "".join(f"{v:>{width}s}" for v in values))

    def fmt(t: tuple[float, ...]) -> str:
        return " / ".join(f"{x:.3f}" for x in t)

    runs = [results[n][1] for n, _ in sides]
    trials = [r["trials"] for r in runs]

    def total(ts: list[dict[str, Any]], key: str) -> str:
        return str(sum(t.get("diagnostics", {}).get(key, 0) for t in ts))

    row("sessions to complete the day", [f"{r['runs']}" + ("" if r["code"] == 0 else
                                         f" (exit {r['code']})") for r in runs])
    row("trials (completed / aborted)", [
        f"{sum(t['event'] == 'trial_completed' for t in ts)} / "
        f"{sum(t['event'] == 'trial_aborted' for t in ts)}" for ts in trials])
    row("samples processed by the loop", [total(ts, "ticks") for ts in trials])
    print("(ms: p50 median trial / p99 median trial / p99 worst trial / max)")
    for label, key in (("lateness: frame on bus → loop has it", "lateness_ms"),
                       ("sensor→command: first frame on bus → sent", "bus_latency_ms"),
                       ("  at the host: last frame received → sent", "latency_ms"),
                       ("period jitter at the host", "jitter_ms")):
        row(label, [fmt(_across(ts, key)) for ts in trials])
    row("bare paced loop lateness (p50/p99/max)", [fmt(results[n][0]) for n, _ in sides])
    row("missed deadlines", [total(ts, "missed_deadlines") for ts in trials])
    row("samples dropped before the engine", [total(ts, "dropped_samples") for ts in trials])
    for r in runs:
        kinds: dict[str, int] = {}
        for reason in r["interrupted"]:
            found = [k for k in FaultKind if re.search(rf"\b{k.value}\b", reason)]
            kind = min(found, key=lambda k: reason.index(k.value)).value if found else reason
            kinds[kind] = kinds.get(kind, 0) + 1
        r["trips"] = f"{sum(kinds.values())}" + "".join(
            f" {k}×{v}" for k, v in sorted(kinds.items()))
    row("watchdog and timeout trips (sessions ended)", [r["trips"] for r in runs])
    row("scheduling (journaled with the trials)", [", ".join(sorted({
        str(t["diagnostics"]["scheduling"]) for t in ts
        if "scheduling" in t.get("diagnostics", {})})) for ts in trials])
    row("realtime_refused journaled", [str(len(r["notices"])) for r in runs])
    row("feedback events read by the client", [str(r["feedback_events"]) for r in runs])
    row("wall time of the day, all sessions (s)", [f"{r['wall']:.0f}" for r in runs])
    for name, r in zip([n for n, _ in sides], runs, strict=True):
        if r["code"] != 0:
            print(f"\n[{name}] exit {r['code']}; its stderr ends:\n{r['stderr']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=("session", "thread"), default="session")
    parser.add_argument("--seconds", type=float, default=600.0,
                        help="seconds of trials (session: a side, over 20 trials)")
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--baseline-seconds", type=float, default=20.0)
    parser.add_argument("--load", choices=("idle", "saturated", "both"), default="both",
                        help="thread mode: run on the machine as it is, with every core "
                        "saturated by bench/load.py, or both, side by side")
    args = parser.parse_args()
    load = load_generator()
    if args.mode == "session":
        session_mode(args, load)
        return
    rate = args.rate
    conditions = ["idle", "saturated"] if args.load == "both" else [args.load]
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
