"""Throughput of a virtual population on SLURM against joblib, on the same machine.

The same multirun — ``--participants`` virtual participants, ``protocol=quick day=all``,
one job each — through ``hydra/launcher=joblib`` (``n_jobs`` = the machine's cores) and
through ``hydra/launcher=slurm`` on a private one-node SLURM cluster of this machine's
cores (tests/slurm_cluster.py: Debian's slurm-wlm and munge, as root), alternated
``--repeat`` times, each run in a fresh folder. A run's wall time is the whole command,
submission and waiting included; jobs/minute is participants over that. The figure is
the ratio slurm/joblib of the medians, measured in the same run (docs/scale-out.md).

    python bench/bench_scale_out.py                      # 8 participants, twice each
    python bench/bench_scale_out.py --participants 20 --repeat 3 --record
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.conftest import cli_command
from tests.slurm_cluster import SlurmCluster


def run_once(launcher: list[str], participants: int, record: bool,
             env: dict[str, str]) -> float:
    """Wall time (s) of one multirun in a fresh folder; raises if it fails."""
    with tempfile.TemporaryDirectory(prefix="hilo-bench-scale-") as cwd:
        args = [*cli_command(), "--multirun", *launcher, "+participant=virtual",
                f"participant.seed=range(1,{participants + 1})", "protocol=quick",
                "day=all", f"record={str(record).lower()}"]
        start = time.perf_counter()
        proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True,
                              check=False, timeout=3600)
        wall = time.perf_counter() - start
        if proc.returncode or f"{participants} jobs done" not in proc.stderr:
            raise SystemExit(f"{' '.join(launcher)} failed ({proc.returncode}):\n"
                             f"{proc.stderr[-3000:]}")
        rows = [len((p / "trials.csv").read_text().splitlines())
                for p in (Path(cwd) / "data" / "quick").iterdir()]
        assert len(rows) == participants and set(rows) == {40}, rows
        return wall


def main() -> None:
    """Measure and print jobs/minute for joblib and SLURM and their ratio."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=8)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--record", action="store_true", help="record MCAP (record=true)")
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    env = {k: v for k, v in os.environ.items() if not k.startswith("HILO_")}
    launchers = {"joblib": ["hydra/launcher=joblib", f"hydra.launcher.n_jobs={cores}"],
                 "slurm": ["hydra/launcher=slurm"]}
    walls: dict[str, list[float]] = {name: [] for name in launchers}
    with tempfile.TemporaryDirectory(prefix="hilo-bench-slurm-") as root:
        cluster = SlurmCluster(Path(root))
        try:
            start = time.perf_counter()
            cluster.start()
            print(f"one-node SLURM cluster ({cores} CPUs) up in "
                  f"{time.perf_counter() - start:.1f} s", flush=True)
            env.update(cluster.env())
            for i in range(args.repeat):
                for name, launcher in launchers.items():
                    wall = run_once(launcher, args.participants, args.record, env)
                    walls[name].append(wall)
                    print(f"  run {i + 1} {name:6s} {wall:6.1f} s  "
                          f"{args.participants / wall * 60:6.1f} jobs/min", flush=True)
        finally:
            cluster.stop()
    load = os.getloadavg()[0]
    print(f"\n{args.participants} participants, protocol=quick day=all, record="
          f"{str(args.record).lower()}, {cores} cores, load average {load:.1f}; median of "
          f"{args.repeat}:")
    rate = {n: args.participants / statistics.median(w) * 60 for n, w in walls.items()}
    for name in launchers:
        print(f"  {name:6s} {statistics.median(walls[name]):6.1f} s  {rate[name]:6.1f} jobs/min")
    print(f"  slurm/joblib throughput ratio: {rate['slurm'] / rate['joblib']:.2f}")


if __name__ == "__main__":
    main()
