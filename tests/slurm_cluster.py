"""A private single-node SLURM cluster for the tests (and bench/): munged, slurmctld, slurmd.

Debian's ``slurm-wlm`` and ``munge`` (``apt-get install -y slurm-wlm munge``), run as
root: one partition of this host's CPUs, ``proctrack/linuxproc``, ``task/none``, no
accounting, every file (config, munge key and socket, state, spool, logs) in one
temporary folder and the daemons on free ports, so nothing of the host's own SLURM (if
any) is touched. :meth:`SlurmCluster.stop` ends every process it started — the daemons,
and the job steps (``slurmstepd``) and jobs slurmd left, found by the ``SLURM_CONF`` of
this cluster in their environment. docs/scale-out.md has the same recipe by hand.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

#: The programs the cluster needs (Debian packages slurm-wlm and munge).
PROGRAMS = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "scancel", "scontrol",
            "sinfo")


class ClusterUnavailable(RuntimeError):
    """The cluster cannot run here; the message says why."""


def missing_programs() -> list[str]:
    """The programs of :data:`PROGRAMS` that are not on the PATH (or in /usr/sbin)."""
    path = os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin", "/sbin"])
    return [p for p in PROGRAMS if shutil.which(p, path=path) is None]


def _program(name: str) -> str:
    path = os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin", "/sbin"])
    found = shutil.which(name, path=path)
    if found is None:
        raise ClusterUnavailable(f"{name} is not installed (apt-get install -y slurm-wlm munge)")
    return found


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _node_line() -> str:
    """This host as slurmd sees it (``NodeName=vm CPUs=2 ... RealMemory=...``)."""
    out = subprocess.run([_program("slurmd"), "-C"], capture_output=True, text=True,
                         check=False, timeout=30).stdout
    line = next((x for x in out.splitlines() if x.startswith("NodeName=")), None)
    if line is None:
        raise ClusterUnavailable(f"slurmd -C did not describe this host: {out!r}")
    return line


class SlurmCluster:
    """One-node SLURM in ``root``; :meth:`start` it, :meth:`stop` it (always)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.conf = root / "slurm.conf"
        self.munge_socket = root / "munge" / "munge.socket"
        self.partition = "hilo"
        self._daemons: list[subprocess.Popen[bytes]] = []

    # -- the environment a client (sbatch, squeue, hilo-protocol) needs -----------------
    def env(self) -> dict[str, str]:
        """Variables that point SLURM's commands at this cluster."""
        return {"SLURM_CONF": str(self.conf)}

    def command(self, *args: str, timeout: float = 60) -> str:
        """Run a SLURM client command (``squeue``, ``scancel``, ...); its stdout."""
        proc = subprocess.run([_program(args[0]), *args[1:]], capture_output=True,
                              text=True, check=False, timeout=timeout,
                              env={**os.environ, **self.env()})
        if proc.returncode:
            raise RuntimeError(f"{' '.join(args)}: exit {proc.returncode}: {proc.stderr}")
        return proc.stdout

    def jobs(self) -> list[tuple[str, str]]:
        """(job id, state) of every job the controller knows, finished ones included."""
        out = self.command("squeue", "-h", "-r", "-t", "all", "-o", "%i|%T")
        return [tuple(line.split("|", 1)) for line in out.splitlines() if line]  # type: ignore[misc]

    # -- start and stop ------------------------------------------------------------------
    def _write_config(self) -> None:
        for sub in ("munge", "state", "spool", "log"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        os.chmod(self.root / "munge", 0o700)
        key = self.root / "munge" / "munge.key"
        key.write_bytes(secrets.token_bytes(1024))
        os.chmod(key, 0o400)
        node = _node_line()
        name = node.split()[0].split("=", 1)[1]
        r = self.root
        self.conf.write_text(f"""\
# A one-node test cluster (tests/slurm_cluster.py)
ClusterName=hilo-test
SlurmctldHost={name}
SlurmctldPort={_free_port()}
SlurmdPort={_free_port()}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket={self.munge_socket}
CredType=cred/munge
StateSaveLocation={r}/state
SlurmdSpoolDir={r}/spool
SlurmctldPidFile={r}/slurmctld.pid
SlurmdPidFile={r}/slurmd.pid
SlurmctldLogFile={r}/log/slurmctld.log
SlurmdLogFile={r}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
MpiDefault=none
ReturnToService=2
MinJobAge=600
KillWait=10
{node} State=UNKNOWN
PartitionName={self.partition} Nodes=ALL Default=YES MaxTime=INFINITE State=UP
""")

    def _spawn(self, *args: str) -> None:
        log = (self.root / "log" / f"{Path(args[0]).name}.out").open("ab")
        self._daemons.append(subprocess.Popen(
            list(args), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env={**os.environ, **self.env()}, start_new_session=True))
        log.close()

    def start(self, timeout: float = 90) -> None:
        """Start munged, slurmctld and slurmd; wait until the node takes jobs.

        Raises :class:`ClusterUnavailable` (after stopping what it started) if it cannot.
        """
        if os.geteuid() != 0:
            raise ClusterUnavailable("starting slurmd needs root (it runs jobs as their user)")
        missing = missing_programs()
        if missing:
            raise ClusterUnavailable(f"{', '.join(missing)} not installed "
                                     "(apt-get install -y slurm-wlm munge)")
        try:
            self._write_config()
            m = self.root / "munge"
            self._spawn(_program("munged"), "--foreground", "--force",
                        f"--socket={self.munge_socket}", f"--key-file={m}/munge.key",
                        f"--pid-file={m}/munged.pid", f"--log-file={m}/munged.log",
                        f"--seed-file={m}/munged.seed")
            self._wait(lambda: self.munge_socket.exists(), timeout, "munged's socket")
            self._spawn(_program("slurmctld"), "-D", "-i", "-f", str(self.conf))
            self._spawn(_program("slurmd"), "-D", "-f", str(self.conf))
            self._wait(self._node_idle, timeout, "the node to be idle")
        except BaseException:
            self.stop()
            raise

    def _node_idle(self) -> bool:
        try:
            out = self.command("sinfo", "-h", "-o", "%T", timeout=10)
        except (RuntimeError, subprocess.TimeoutExpired):
            return False
        return out.strip() == "idle"

    def _wait(self, ready: object, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if callable(ready) and ready():
                return
            dead = [d for d in self._daemons if d.poll() is not None]
            if dead:
                raise ClusterUnavailable(f"{Path(str(dead[0].args[0])).name} exited with "
                                         f"{dead[0].returncode} while waiting for {what}: "
                                         f"{self.log_tail()}")
            time.sleep(0.2)
        raise ClusterUnavailable(f"timed out after {timeout:.0f} s waiting for {what}: "
                                 f"{self.log_tail()}")

    def log_tail(self, chars: int = 1500) -> str:
        """The end of every daemon's log, for a failure message."""
        parts = []
        for log in [*sorted((self.root / "log").glob("*")), self.root / "munge" / "munged.log"]:
            if log.is_file():
                parts.append(f"--- {log.name}\n{log.read_text(errors='replace')[-chars:]}")
        return "\n".join(parts)

    def stop(self) -> None:
        """Cancel every job, end the daemons, then anything of this cluster still alive."""
        if any(d.poll() is None for d in self._daemons):
            with contextlib.suppress(Exception):
                self.command("scancel", "--full", f"--partition={self.partition}",
                             timeout=10)
        for daemon in reversed(self._daemons):  # slurmd, slurmctld, munged
            if daemon.poll() is None:
                daemon.send_signal(signal.SIGTERM)
            try:
                daemon.wait(timeout=15)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(daemon.pid, signal.SIGKILL)
                daemon.wait(timeout=15)
        self._daemons.clear()
        deadline = time.monotonic() + 15
        while (left := self.leftover_processes()) and time.monotonic() < deadline:
            for pid in left:  # slurmstepd and the jobs it ran
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            time.sleep(0.1)

    def leftover_processes(self) -> list[int]:
        """Live processes (not this one) whose environment names this cluster's config."""
        marker = f"SLURM_CONF={self.conf}".encode()
        found = []
        for proc in Path("/proc").iterdir():
            if not proc.name.isdigit() or int(proc.name) == os.getpid():
                continue
            try:
                environ = (proc / "environ").read_bytes()
            except OSError:
                continue
            if marker in environ.split(b"\0"):
                found.append(int(proc.name))
        return found
