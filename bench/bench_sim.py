"""Speed of the simulated device: milliseconds per 60-s trial, against baselines.

Runs 60-s trials through the ``sim`` driver (1-s blocks, as the engine receives them)
for a few virtual participants and prints the median time of an assisted trial as ratios
against baselines measured in the same run: the real time of the walking it simulates
(60 s), an unassisted trial (the same loop with the controller off) and the same trials
with the pure-Python kernel (``HILO_NO_JIT=1``). It then times the compiled kernel's
first call in fresh processes, with an empty numba cache (compiling) and with the cache
that left (loading), and ends with the time the paper's two-day protocol (~950 000
samples) would take. The whole protocol through the CLI: ``bench/bench_protocol.py``.

    python bench/bench_sim.py            # 5 participants × 6 trials
    python bench/bench_sim.py --quick    # 2 participants × 3 trials
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from hilo_protocol.clock import SimulatedClock
from hilo_protocol.controller import ControllerSettings
from hilo_protocol.core_types import TrialCommand
from hilo_protocol.device_context import DeviceContext, DeviceLimits
from hilo_protocol.drivers.sim import SimulatedExoskeleton
from hilo_protocol.reference_path import NORMATIVE_FOURIER, path_from_fourier
from hilo_protocol.sim import PathTables, SimState, TrialSimulation, draw_participant, loop

PROTOCOL_SAMPLES = 950_000
#: A fresh process's first trial: prints the kernel's first-call seconds and cache use.
FIRST_CALL = """
import numpy as np
from hilo_protocol.controller import ControllerSettings
from hilo_protocol.reference_path import NORMATIVE_FOURIER, path_from_fourier
from hilo_protocol.sim import PathTables, SimState, TrialSimulation, draw_participant, loop
tables = PathTables(path_from_fourier(NORMATIVE_FOURIER, 1000))
controller = ControllerSettings(dead_band_rad=0.0175, critical_damping=10.0, torque_limit=40.0)
TrialSimulation(draw_participant(1), tables, controller, 40.0, 100.0, 1,
                np.full((2, 2), 100.0), True, 1.0, 1, SimState()).run()
print(loop.compile_seconds, loop.loaded_from_cache)
"""


def context(seed: int) -> DeviceContext:
    return DeviceContext(
        participant_id=f"B{seed}", participant_seed=seed, trained_leg="right",
        reference_path=path_from_fourier(NORMATIVE_FOURIER, 1000),
        controller=ControllerSettings(dead_band_rad=float(np.radians(1.0)),
                                      critical_damping=10.0, torque_limit=40.0),
        limits=DeviceLimits(400.0, 40.0), rate_hz=100.0, clock=SimulatedClock(),
        options={"block_s": 1.0},
    )


def timed_trials(seed: int, trials: int, assisted: bool) -> list[float]:
    """Seconds per 60-s trial, one driver walking ``trials`` trials in a row."""
    driver = SimulatedExoskeleton(context(seed))
    driver.start_day(1, None)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(trials):
        k = np.full((2, 2), 50.0)
        k[1] = rng.uniform(0.0, 400.0, size=2)
        command = TrialCommand(f"b{i}", 60.0, k, assisted, 100 + i)
        start = time.perf_counter()
        driver.run_trial(command, lambda block: None)
        out.append(time.perf_counter() - start)
    return out


def kernel_seconds(seed: int, trials: int, jit: bool) -> list[float]:
    """Seconds of the closed loop alone (``TrialSimulation.run``) per 60-s trial."""
    ctx = context(seed)
    person = draw_participant(seed)
    tables = PathTables.cached(ctx.reference_path)
    out = []
    for i in range(trials):
        k = np.full((2, 2), 50.0)
        k[1] = (200.0, 300.0)
        sim = TrialSimulation(person, tables, ctx.controller, 40.0, 100.0, 1, k, True, 60.0,
                              100 + i, SimState(), jit=jit)
        start = time.perf_counter()
        sim.run()
        out.append(time.perf_counter() - start)
    return out


def first_calls() -> tuple[tuple[float, bool], tuple[float, bool]]:
    """(seconds, from cache) of the kernel's first call in a fresh process, with an
    empty numba cache and then with the cache the first process wrote."""
    with tempfile.TemporaryDirectory() as cache:
        env = {k: v for k, v in os.environ.items() if not k.startswith("HILO_")}
        env["NUMBA_CACHE_DIR"] = cache
        out = []
        for _ in range(2):
            proc = subprocess.run([sys.executable, "-c", FIRST_CALL], env=env, check=True,
                                  capture_output=True, text=True)
            seconds, hit = proc.stdout.split()
            out.append((float(seconds), hit == "True"))
        return out[0], out[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    people, trials = (2, 3) if args.quick else (5, 6)
    timed_trials(1, 1, True)  # path tables, imports, the compiled kernel
    assisted = [t for s in range(1, people + 1) for t in timed_trials(s, trials, True)]
    unassisted = [t for s in range(1, people + 1) for t in timed_trials(s, trials, False)]
    os.environ[loop.NO_JIT_ENV] = "1"
    try:
        python = [t for s in range(1, people + 1) for t in timed_trials(s, 1, True)]
    finally:
        del os.environ[loop.NO_JIT_ENV]
    a_ms = 1000.0 * statistics.median(assisted)
    u_ms = 1000.0 * statistics.median(unassisted)
    p_ms = 1000.0 * statistics.median(python)
    print(f"assisted 60-s trial:    {a_ms:7.1f} ms (median of {len(assisted)}; "
          f"min {1000 * min(assisted):.1f}, max {1000 * max(assisted):.1f})")
    print(f"unassisted 60-s trial:  {u_ms:7.1f} ms   (baseline: controller off)")
    print(f"pure-Python kernel:     {p_ms:7.1f} ms   (baseline: HILO_NO_JIT=1, "
          f"median of {len(python)})")
    print(f"ratio assisted / unassisted:      {a_ms / u_ms:6.2f}")
    print(f"ratio compiled / pure Python:     {a_ms / p_ms:6.3f} ({p_ms / a_ms:.0f}× faster)")
    k_jit = 1000.0 * statistics.median([t for s in range(1, people + 1)
                                        for t in kernel_seconds(s, trials, True)])
    k_py = 1000.0 * statistics.median([t for s in range(1, people + 1)
                                       for t in kernel_seconds(s, 1, False)])
    print(f"closed loop alone (TrialSimulation.run): {k_jit:.2f} ms compiled, "
          f"{k_py:.1f} ms pure Python ({k_py / k_jit:.0f}×); the rest of a trial is its "
          "set-up and the driver's checks")
    print(f"ratio assisted / real time (60 s): {a_ms / 60_000.0:.5f} "
          f"(simulates {60_000.0 / a_ms:,.0f}× faster than walking)")
    (cold, cold_hit), (warm, warm_hit) = first_calls()
    print(f"first call in a fresh process: {cold:.2f} s with an empty numba cache "
          f"({'loaded' if cold_hit else 'compiled'}), {warm:.2f} s with the cache "
          f"({'loaded' if warm_hit else 'compiled'})")
    protocol_s = a_ms / 1000.0 * PROTOCOL_SAMPLES / 6000
    print(f"two-day protocol, ~{PROTOCOL_SAMPLES:,} samples: ~{protocol_s:.1f} s "
          f"({protocol_s / (PROTOCOL_SAMPLES / 100.0):.5f} of its real time)")


if __name__ == "__main__":
    main()
