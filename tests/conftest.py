"""Shared fixtures: run the real CLI as a subprocess, in a temporary working folder.

Hypothesis runs without its per-example deadline and without the "too slow" health check:
the properties here are about values, not speed, and the suite must pass on a machine
saturated by other work (.ci/run runs it that way). Speed is bench/'s business.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from tests.slurm_cluster import ClusterUnavailable, SlurmCluster

settings.register_profile("hilo", deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("hilo")


def cli_command() -> list[str]:
    """The installed console script if there is one beside this Python, else -m."""
    script = Path(sys.executable).with_name("hilo-protocol")
    if script.exists():
        return [str(script)]
    found = shutil.which("hilo-protocol")
    return [found] if found else [sys.executable, "-m", "hilo_protocol"]


@dataclass
class Run:
    """The outcome of one CLI run."""

    returncode: int
    stdout: str
    stderr: str


class CLI:
    """Runs ``hilo-protocol`` in ``cwd`` with a data folder of its own."""

    def __init__(self, cwd: Path) -> None:
        self.cwd = cwd
        self.data = cwd / "data"

    def env(self, **extra: str) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("HILO_")}
        env.update(extra)
        return env

    def run(self, *args: str, timeout: float = 300, **env: str) -> Run:
        proc = subprocess.run([*cli_command(), *args], cwd=self.cwd, env=self.env(**env),
                              capture_output=True, text=True, timeout=timeout, check=False)
        return Run(proc.returncode, proc.stdout, proc.stderr)

    def popen(self, *args: str, **env: str) -> subprocess.Popen[str]:
        return subprocess.Popen([*cli_command(), *args], cwd=self.cwd, env=self.env(**env),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def participant(self, pid: str, study: str = "hilo-gait-training") -> Path:
        return self.data / study / pid


def communicate_or_dump(proc: subprocess.Popen[str], timeout: float) -> tuple[str, str]:
    """``proc.communicate(timeout)``; a CLI that has not ended by then is asked for every
    thread's stack (SIGUSR1: the CLI's faulthandler), killed, and fails the test with its
    stderr and those stacks — a hang says where it hangs."""
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)
        try:
            _out, err = proc.communicate(timeout=3)
        except subprocess.TimeoutExpired:
            proc.kill()
            _out, err = proc.communicate()
        raise AssertionError(f"the CLI had not ended {timeout:g} s on; its stderr, with "
                             f"every thread's stack at the end:\n{err}") from None


@pytest.fixture
def cli(tmp_path: Path) -> CLI:
    """A CLI runner in an empty temporary folder (not the repository)."""
    return CLI(tmp_path)


@pytest.fixture(scope="session")
def slurm_cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SlurmCluster]:
    """A private single-node SLURM (munged, slurmctld, slurmd) for the test session.

    Skipped where slurm-wlm and munge are not installed or cannot start (not root, ...);
    under CI (``CI=true``, .ci/run installs them) that fails instead. Every process it
    started — daemons, job steps, jobs — is ended afterwards, also when a test failed.
    """
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher",
                        reason="hydra/launcher=slurm needs the slurm extra")
    cluster = SlurmCluster(tmp_path_factory.mktemp("slurm"))
    try:
        cluster.start()
    except ClusterUnavailable as exc:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"the test SLURM cluster did not start, but CI must run the SLURM "
                        f"tests (.ci/run installs slurm-wlm and munge): {exc}")
        pytest.skip(f"no test SLURM cluster: {exc}")
    try:
        yield cluster
    finally:
        cluster.stop()
