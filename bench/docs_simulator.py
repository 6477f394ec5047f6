"""docs/simulator.md's generated blocks: the calibration targets
(bench/bench_calibration.py), the shipped participants' true optima, and the simulator's
speed (measured, not checked)."""

from __future__ import annotations

import numpy as np
from docs_runs import Runs


def calibration(runs: Runs) -> str:
    """bench_calibration's table: target, paper sentence, measured value, pass/fail."""
    import bench_calibration

    return bench_calibration.markdown(runs.calibration)


def optima(runs: Runs) -> str:
    """Each shipped participant's true optimum on the grid, and what it says."""
    o = runs.optima
    grid = np.asarray(o.grid)
    lo, hi = grid.min(), grid.max()
    people = list(o.costs)
    where, best, k0_excess = {}, {}, {}
    i0 = int(np.argmin(np.abs(grid - o.baseline)))
    for p, costs in o.costs.items():
        h, k = np.unravel_index(int(np.argmin(costs)), costs.shape)
        where[p] = (float(grid[h]), float(grid[k]))
        best[p] = float(costs[h, k])
        k0_excess[p] = float(costs[i0, i0]) / best[p] - 1.0
    step = grid[1] - grid[0]
    rows = ["| | " + " | ".join(people) + " |", "|---|" + "---|" * len(people),
            "| `participant.seed` | " + " | ".join(str(o.seeds[p]) for p in people) + " |",
            "| true optimum (hip, knee) Nm/rad | "
            + " | ".join(f"({h:.0f}, {k:.0f})" for h, k in where.values()) + " |",
            "| its expected cost | " + " | ".join(f"{best[p]:.2f}" for p in people) + " |",
            f"| ({o.baseline:.0f}, {o.baseline:.0f}) costs more by | "
            + " | ".join(f"{100 * k0_excess[p]:.0f} %" for p in people) + " |"]
    interior = [p for p, (h, k) in where.items() if lo < h < hi and lo < k < hi]
    at_zero = [p for p, (h, k) in where.items() if h == 0 and k == 0]
    knee = [p for p, (h, k) in where.items() if k > h]
    knees = [k for _, k in where.values()]
    n = len(people)
    rows += ["", f"(grid of {step:.0f} Nm/rad from {lo:.0f} to {hi:.0f}, the mean of "
             f"{o.trials} common-random-number trials of a practised participant used to the "
             "stiffness; `hilo_protocol.sim.truth`, the rehearsal's settings.) "
             f"{len(interior)} of {n} optima are interior, {len(at_zero)} at K = 0 (no "
             f"assistance); the knee is stiffer than the hip in {len(knee)} of {n}, its "
             f"optimum {min(knees):.0f}–{max(knees):.0f} Nm/rad; "
             f"({o.baseline:.0f}, {o.baseline:.0f}) costs "
             f"{100 * min(k0_excess.values()):.0f}–{100 * max(k0_excess.values()):.0f} % "
             "more than the optimum."]
    return "\n".join(rows)


def speed(runs: Runs) -> str:
    """The speed table: trial, kernel, CLI and in-process days (measured, not checked)."""
    s = runs.speed
    real = s.real_s
    rows = ["| | measured |", "|---|---|",
            f"| 60-s trial through the driver (median) | {s.trial_ms:.1f} ms "
            f"({60_000 / s.trial_ms:,.0f}× real time) |",
            f"| of which the closed loop, compiled | {s.loop_ms:.1f} ms |",
            f"| the rest of the trial (set-up, the driver's checks) | "
            f"{s.trial_ms - s.loop_ms:.1f} ms |",
            f"| the closed loop in pure Python (`HILO_NO_JIT=1`) | {s.python_ms:.0f} ms "
            f"({s.python_ms / s.loop_ms:.0f}× the compiled) |",
            f"| CLI `day=1` then `day=2`, recording on (two processes) | "
            f"{s.cli_wall_s:.1f} s wall, {s.cli_cpu_s:.1f} s CPU: {real / s.cli_wall_s:,.0f}×, "
            f"{s.cli_wall_s / s.kernel_s:.1f}× the loop |"]
    if s.all_wall_s is not None and s.all_cpu_s is not None:
        rows.append(f"| the same in one process, `day=all` | {s.all_wall_s:.1f} s wall, "
                    f"{s.all_cpu_s:.1f} s CPU: {real / s.all_wall_s:,.0f}×, "
                    f"{s.all_wall_s / s.kernel_s:.1f}× the loop |")
    rows.append(f"| in-process `run_session`, both days, with / without recording | "
                f"{s.inproc_record_s:.1f} / {s.inproc_norecord_s:.1f} s: "
                f"{real / s.inproc_record_s:,.0f}× / {real / s.inproc_norecord_s:,.0f}×, "
                f"{s.inproc_record_s / s.kernel_s:.1f}× / "
                f"{s.inproc_norecord_s / s.kernel_s:.1f}× the loop |")
    rows.append(f"| the compiled closed loop alone, both days (the limit) | {s.kernel_s:.2f} s: "
                f"{real / s.kernel_s:,.0f}× |")
    rows += ["", f"Measured by `bench/regenerate_docs.py` ({s.machine}), one run each; the "
             f"protocol is {real:,.0f} s of trials and breaks. \"× the loop\" is a wall time "
             "over the compiled closed loop's own time in the same run (the in-process run "
             "without recording): what moves less with a shared machine's speed."]
    return "\n".join(rows)
