"""SLURM without accounting: follow submitit's jobs with ``squeue`` when ``sacct`` cannot.

submitit (behind ``hydra/launcher=slurm``) asks ``sacct`` for the state of the jobs it
waits for. On a cluster without accounting storage (a one-node test cluster, a small lab
cluster: ``AccountingStorageType=accounting_storage/none``) every such call fails, and
submitit logs ``Bypassing sacct error ... Slurm accounting storage is disabled`` each
time — hundreds of lines over a long sweep — and cannot tell that a job which died
without a result (killed, out of memory, node lost) has ended, so it would wait for it
forever. :func:`install` (called by the multirun's launcher setup, cli.MultirunReport)
checks once: where ``sacct`` works nothing changes; where accounting is disabled it says
so in one line and submitit follows the jobs with ``squeue`` (the controller's memory of
them, ``MinJobAge`` seconds after they end) instead. Any ``sacct`` warning submitit
still logs is shown once, not every poll.
"""

from __future__ import annotations

import getpass
import logging
import subprocess
import sys
from typing import Any

#: What sacct says on a cluster without accounting storage.
NO_ACCOUNTING = "accounting storage is disabled"
#: submitit's warning each time sacct fails.
SACCT_WARNING = "Bypassing sacct error"
#: The state given to a job squeue no longer lists: it ended over MinJobAge ago.
GONE = "ENDED"


def accounting_disabled() -> bool:
    """Whether this cluster's ``sacct`` refuses for want of accounting (or is missing)."""
    try:
        proc = subprocess.run(["sacct", "--noheader", "-X", "-j", "1"], capture_output=True,
                              text=True, timeout=60, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return True
    return proc.returncode != 0 and NO_ACCOUNTING in proc.stderr + proc.stdout


class OnceFilter(logging.Filter):
    """Let the first record whose message contains ``prefix`` through, drop the rest."""

    def __init__(self, prefix: str) -> None:
        super().__init__()
        self.prefix = prefix
        self.seen = False

    def filter(self, record: logging.LogRecord) -> bool:
        """False for every matching record after the first."""
        if self.prefix not in record.getMessage():
            return True
        if self.seen:
            return False
        self.seen = True
        return True


def _squeue_watcher() -> Any:
    from submitit.slurm.slurm import SlurmInfoWatcher

    class SqueueWatcher(SlurmInfoWatcher):
        """submitit's SLURM watcher asking ``squeue`` (every state) instead of ``sacct``."""

        def _make_command(self) -> list[str] | None:
            if super()._make_command() is None:  # nothing left to watch
                return None
            return ["squeue", "--noheader", "--array", "--states=all",
                    f"--user={getpass.getuser()}", "--format=%i|%T|%N"]

        def read_info(self, string: bytes | str) -> dict[str, dict[str, str]]:
            if isinstance(string, bytes):
                string = string.decode()
            info = super().read_info("JobID|State|NodeList\n" + string)
            for job in self._registered - self._finished:
                if job not in info and job.split("_")[0] not in info:
                    info[job] = {"JobID": job, "State": GONE}  # purged: long ended
            return info

    return SqueueWatcher(delay_s=600)


_installed = False


def install() -> None:
    """Set submitit up for this cluster: squeue where sacct has no accounting; one warning."""
    global _installed
    if _installed:
        return
    _installed = True
    logging.getLogger("submitit").addFilter(OnceFilter(SACCT_WARNING))
    if not accounting_disabled():
        return
    from submitit.slurm.slurm import SlurmJob

    SlurmJob.watcher = _squeue_watcher()
    print("hilo-protocol: SLURM accounting is disabled on this cluster (sacct); following "
          "the jobs with squeue instead", file=sys.stderr)
