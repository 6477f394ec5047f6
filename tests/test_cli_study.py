"""The mission path from the command line: the paper's two days on the simulator."""

from __future__ import annotations

import csv

import pytest

from tests.conftest import CLI


def table(cli: CLI, pid: str) -> list[dict[str, str]]:
    with open(cli.participant(pid) / "trials.csv") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_paper_protocol_two_days_then_reproducible(cli: CLI) -> None:
    for day in (1, 2):
        run = cli.run("+participant=S1", f"day={day}")
        assert run.returncode == 0, run.stderr[-2000:]
        assert "Traceback" not in run.stderr
    rows = table(cli, "S1")
    opt = [r for r in rows if r["phase"] == "optimisation"]
    assert len(opt) == 70
    assert sorted({int(r["generation"]) for r in opt}) == list(range(1, 11))
    assert all(sum(1 for r in opt if int(r["generation"]) == g) == 7 for g in range(1, 11))
    val = [r for r in rows if r["phase"] == "validation"]
    assert len(val) == 24  # 3 rounds × 4 conditions × 2 days
    assert len({r["step"] for r in rows}) == len(rows)  # each once
    folder = cli.participant("S1")
    assert sorted(p.name for p in (folder / "sessions").iterdir()) == [
        "d1-session01.yaml", "d2-session02.yaml"]
    # a rerun of a complete day touches nothing
    before = (folder / "journal.jsonl").read_bytes()
    assert cli.run("+participant=S1", "day=2").returncode == 0
    assert (folder / "journal.jsonl").read_bytes() == before
    # the same from scratch in another data folder: identical table
    again = CLI(cli.cwd / "again")
    again.cwd.mkdir()
    for day in (1, 2):
        assert again.run("+participant=S1", f"day={day}").returncode == 0
    assert (again.participant("S1") / "trials.csv").read_bytes() == (
        folder / "trials.csv").read_bytes()


def test_participants_differ(cli: CLI) -> None:
    for pid in ("S1", "S2"):
        assert cli.run(f"+participant={pid}", "protocol=quick").returncode == 0
    a = (cli.data / "quick" / "S1" / "trials.csv").read_text()
    b = (cli.data / "quick" / "S2" / "trials.csv").read_text()
    assert a != b


def test_a_labs_own_study_in_its_config_dir(cli: CLI) -> None:
    lab = cli.cwd / "mylab"
    (lab / "protocol").mkdir(parents=True)
    (lab / "participant").mkdir()
    (lab / "protocol" / "pilot.yaml").write_text(
        "name: pilot\ndays: 1\nsequence: [optimisation, validation]\n"
        "optimisation: {bouts_per_day: 1, trial_s: 10, discard_s: 2, break_s: 0}\n"
        "validation: {rounds: 1, trial_s: 10, discard_s: 2, conditions: [baseline, best],"
        " randomise: false, break_between_rounds_s: 0}\n")
    (lab / "participant" / "P01.yaml").write_text("id: P01\ntrained_leg: left\nseed: 7\n")
    run = cli.run("--config-dir", str(lab), "protocol=pilot", "+participant=P01")
    assert run.returncode == 0, run.stderr[-2000:]
    with open(cli.data / "pilot" / "P01" / "trials.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["step"] for r in rows][-2:] == ["d1/validation/round1/baseline",
                                               "d1/validation/round1/best"]
    assert len(rows) == 9
