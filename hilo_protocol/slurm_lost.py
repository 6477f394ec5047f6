"""SLURM jobs lost without a result are failed jobs of the summary, not the sweep's end.

A job that ends without a result — killed (SIGKILL, out of memory, ``scancel`` after
KillWait), its node lost, a crash — leaves submitit nothing to return, and
hydra-submitit-launcher then ends the whole sweep with submitit's traceback, the other
jobs' outcomes unreported. While :func:`install` is in force (cli.MultirunReport, for
``hydra/launcher=slurm``) the launcher waits for every job instead, and such a job's
``result.json`` is written here (exit 1, with its SLURM state and the log to read), so
the multirun's summary lists it with the others. Its participant is resumable as after a
power cut: rerun the same command.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

#: The exit code given to a job that ended without a result.
EXIT_LOST = 1

_original: Any = None


def lost_job_result(job: Any, error: Exception, sweep: Path) -> Any:
    """Record a job that produced no result in its ``result.json``; a JobReturn for it.

    ``job`` is a submitit job of hydra-submitit-launcher, whose submitted call's first
    arguments are the job's overrides, the sweep-folder key and the job's number.
    """
    from hydra.core.utils import JobReturn, JobStatus, filter_overrides

    overrides, _key, num = job.submission().args[:3]
    result_file = sweep / str(num) / "result.json"
    if not result_file.exists():  # else it wrote its own before it was lost
        result_file.parent.mkdir(parents=True, exist_ok=True)
        reason = (f"SLURM job {job.job_id} ended without a result (state {job.state}: "
                  f"killed, out of memory, its node lost? see {job.paths.stderr}); "
                  "resumable: rerun the same command")
        result = {"job": num, "participant": f"job {num}", "exit_code": EXIT_LOST,
                  "error": reason, "submitit": (str(error).splitlines() or [""])[0],
                  "overrides": filter_overrides(list(overrides))}
        result_file.write_text(json.dumps(result, indent=1) + "\n")
    return JobReturn(overrides=list(overrides), status=JobStatus.COMPLETED,
                     _return_value=EXIT_LOST)


def install(sweep: Path) -> None:
    """Until :func:`uninstall`, a submitit job without a result gives :func:`lost_job_result`."""
    global _original
    from submitit.core import core, utils

    if _original is not None:
        return
    _original = results = core.Job.results

    def tolerant(job: Any) -> list[Any]:
        try:
            return results(job)
        except utils.UncompletedJobError as exc:
            return [lost_job_result(job, exc, sweep)]

    # a plain function in place of submitit's generic method, for the sweep's length
    core.Job.results = tolerant  # type: ignore[method-assign,assignment]


def uninstall() -> None:
    """Give submitit its own ``Job.results`` back."""
    global _original
    if _original is None:
        return
    from submitit.core import core

    core.Job.results = _original  # type: ignore[method-assign]
    _original = None
