"""Optimiser benchmark: every optimiser on the same virtual population, scored on truth.

Runs the paper's two-day protocol (70 evaluations) for ``--participants`` virtual
participants under each optimiser — one Hydra multirun with the joblib launcher over all
cores, participants × optimisers, ``day=all`` — then ``hilo-rehearse`` on the result
(docs/rehearse.md): relative regret of each recommendation after 35 and 70 evaluations
(median, IQR), paired Wilcoxon tests against the recommended optimiser, and the
validation power. Timing figures are ratios against the protocol's real duration,
measured in the same run.

    python bench/bench_optimizers.py                      # 50 participants, all optimisers
    python bench/bench_optimizers.py --participants 10    # a quicker look
    python bench/bench_optimizers.py --first-seed 51      # another population (V51–V100)
    python bench/bench_optimizers.py --keep out/          # keep the data (default: temp)

:func:`run_population` is the same run for other scripts (bench/regenerate_docs.py
writes docs/optimizers.md's tables from it).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hilo_protocol.config.load import load_yaml
from hilo_protocol.config.schema import ProtocolConfig
from hilo_protocol.day_plan import compile_day
from hilo_protocol.resources import protocols_dir

OPTIMIZERS = ("paper", "pycma", "pycma_noise", "tpe", "surrogate")


def script(name: str) -> list[str]:
    """A console script of this environment (beside the running Python)."""
    path = Path(sys.executable).with_name(name)
    return [str(path)] if path.exists() else [name]


def protocol_seconds(name: str = "paper", popsize: int = 7) -> float:
    """Real duration of every day of the protocol: trials and breaks, seconds."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.merge(OmegaConf.structured(ProtocolConfig),
                          load_yaml(protocols_dir() / f"{name}.yaml"))
    protocol = OmegaConf.to_object(cfg)
    assert isinstance(protocol, ProtocolConfig)
    return sum(step.duration_s for day in range(1, protocol.days + 1)
               for step in compile_day(protocol, "V1", day, popsize).steps)


@dataclass
class Population:
    """One benchmark run: the ``hilo-rehearse`` report and the run's timings."""

    participants: int
    first_seed: int
    optimizers: tuple[str, ...]
    report: dict[str, Any]  # rehearsal.json
    printed: str  # what hilo-rehearse printed
    wall_s: float  # the multirun, all cores
    score_s: float  # hilo-rehearse
    real_s: float  # the protocol's real duration of every study
    load: float = float("nan")  # the machine's 1-min load average after the multirun

    @property
    def studies(self) -> int:
        """Two-day studies run."""
        return self.participants * len(self.optimizers)


def run_population(participants: int = 50, first_seed: int = 1,
                   optimizers: tuple[str, ...] = OPTIMIZERS, work: Path | None = None,
                   log: Callable[[str], None] = print) -> Population:
    """Run the population under every optimiser in ``work`` (a temporary folder, removed,
    by default) and score it with ``hilo-rehearse``; exits with the failing step's
    stderr if a run fails."""
    keep = work is not None
    folder = work or Path(tempfile.mkdtemp(prefix="hilo-bench-optimizers-"))
    folder.mkdir(parents=True, exist_ok=True)
    n = participants
    command = [*script("hilo-protocol"), "--multirun", "hydra/launcher=joblib",
               "+participant=virtual",
               f"participant.seed=range({first_seed},{first_seed + n})",
               f"optimizer={','.join(optimizers)}", "day=all", "console=plain",
               "record=false",  # ~65 MB a participant-day otherwise: 30 GB for 250 studies
               "data_dir=rehearsal/${hydra:runtime.choices.optimizer}"]
    log(f"{n} participants × {len(optimizers)} optimisers in {folder}")
    try:
        t0 = time.monotonic()
        done = subprocess.run(command, cwd=folder, capture_output=True, text=True,
                              check=False)
        wall = time.monotonic() - t0
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        if done.returncode != 0:
            sys.exit(f"multirun failed ({done.returncode}):\n{done.stderr[-3000:]}")
        t1 = time.monotonic()
        scored = subprocess.run([*script("hilo-rehearse"), "rehearsal"], cwd=folder,
                                capture_output=True, text=True, check=False)
        score_wall = time.monotonic() - t1
        if scored.returncode != 0:
            sys.exit(f"hilo-rehearse failed ({scored.returncode}):\n"
                     f"{scored.stderr[-3000:]}")
        report = json.loads((folder / "rehearsal" / "rehearsal.json").read_text())
    finally:
        if not keep:
            shutil.rmtree(folder, ignore_errors=True)
    return Population(n, first_seed, tuple(optimizers), report, scored.stdout, wall,
                      score_wall, protocol_seconds() * n * len(optimizers), load)


def main() -> None:
    """Run the population, score it, print the table and the timings."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--participants", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=1,
                    help="virtual participants first-seed … first-seed + participants − 1 "
                         "(e.g. 51 for a population held out from the default one)")
    ap.add_argument("--optimizers", nargs="+", default=list(OPTIMIZERS))
    ap.add_argument("--keep", type=Path, default=None, help="data folder to keep")
    args = ap.parse_args()
    run = run_population(args.participants, args.first_seed, tuple(args.optimizers),
                         args.keep, log=lambda line: print(line, flush=True))
    print(run.printed, end="")
    wall = run.wall_s
    print(f"\nmultirun: {run.studies} two-day studies in {wall:.0f} s wall "
          f"({wall / run.studies:.2f} s per study on all cores); real protocol time "
          f"{run.real_s / 3600:.0f} h → speed-up {run.real_s / wall:,.0f}× real time "
          "(baseline = the protocol's own duration)")
    print(f"hilo-rehearse: {run.score_s:.0f} s ({run.report['seconds']:.0f} s of true costs)")


if __name__ == "__main__":
    main()
