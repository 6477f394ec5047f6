"""hilo_protocol.slurm_watch without a cluster: squeue's answer read as submitit reads
sacct's, and submitit's sacct warning shown once (tests/test_slurm.py runs it for real)."""

from __future__ import annotations

import logging

import pytest

from hilo_protocol import slurm_watch

pytest.importorskip("submitit", reason="hydra/launcher=slurm needs the slurm extra")


def test_squeue_states_are_read_and_a_purged_job_has_ended() -> None:
    watcher = slurm_watch._squeue_watcher()
    for job in ("7_0", "7_1", "7_2", "7_3", "5_0"):
        watcher.register_job(job)
    command = watcher._make_command()
    assert command[0] == "squeue" and "--states=all" in command and "--array" in command
    # a running task, a finished one, the array's pending rest; 5_0 is no longer known
    info = watcher.read_info(b"7_0|RUNNING|vm\n7_1|COMPLETED|vm\n7_[2-3%2]|PENDING|\n")
    assert info["7_0"]["State"] == "RUNNING" and info["7_1"]["State"] == "COMPLETED"
    assert info["7_2"]["State"] == info["7_3"]["State"] == "PENDING"
    assert info["5_0"]["State"] == slurm_watch.GONE
    watcher._info_dict.update(info)
    assert watcher.is_done("5_0", mode="cache") and watcher.is_done("7_1", mode="cache")
    assert not watcher.is_done("7_0", mode="cache")
    assert not watcher.is_done("7_2", mode="cache")


def test_the_sacct_warning_is_shown_once(caplog: pytest.LogCaptureFixture) -> None:
    logger = logging.getLogger("test-slurm-watch")
    once = slurm_watch.OnceFilter(slurm_watch.SACCT_WARNING)
    logger.addFilter(once)
    try:
        with caplog.at_level(logging.WARNING, logger="test-slurm-watch"):
            for call in range(1, 6):
                logger.warning("Call #%d - Bypassing sacct error Command '['sacct']' "
                               "returned non-zero exit status 1., status may be "
                               "inaccurate.", call)
            logger.warning("another warning")
    finally:
        logger.removeFilter(once)
    assert [r.getMessage()[:8] for r in caplog.records] == ["Call #1 ", "another "]
