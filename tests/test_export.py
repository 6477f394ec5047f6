"""``hilo-export``: a short simulated study exported by the real command, read back.

The study (``protocol=quick`` with short trials) has three participants: S1 ran both
days; S2's day 1 was killed mid-trial (SIGKILL at a crash point, not resumed), so its
recording has no summary and its last trial is cut short; S3's day 1 was killed and then
resumed, so the day has two recordings and an aborted attempt. Each format is written by
``hilo-export`` as a process and read back with plain readers written here: the values
are the recording's samples exactly, the BIDS events are the journal's, and the BIDS
validator (``bids-validator-deno``, the schema validator of BIDS 1.10) accepts the dataset.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hilo_protocol.recording import iter_events, list_recordings, load_trial
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import read_journal
from tests.conftest import CLI, Run

#: A short study: the quick protocol's structure with short trials.
SHORT = ["protocol=quick", "protocol.familiarisation.duration_s=4",
         "protocol.optimisation.trial_s=4", "protocol.optimisation.discard_s=1",
         "protocol.optimisation.break_s=5", "protocol.validation.trial_s=4",
         "protocol.validation.discard_s=1", "protocol.final.trial_s=4",
         "protocol.final.discard_s=1", "optimizer.popsize=4"]
#: The block of samples (1 s each) after which a killed session dies: in bout 1, trial 2.
KILL_AT = "recorder.after_samples:10"


def _script(name: str, module: str) -> list[str]:
    script = Path(sys.executable).with_name(name)
    if script.exists():
        return [str(script)]
    found = shutil.which(name)
    return [found] if found else [sys.executable, "-m", module]


def export(cwd: Path, *args: str) -> Run:
    """``hilo-export ARGS`` as a process in ``cwd``."""
    proc = subprocess.run([*_script("hilo-export", "hilo_protocol.export.cli"), *args],
                          cwd=cwd, capture_output=True, text=True, timeout=300, check=False)
    return Run(proc.returncode, proc.stdout, proc.stderr)


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> CLI:
    """The three participants' data in ``data/quick/``."""
    cli = CLI(tmp_path_factory.mktemp("study"))
    for day in (1, 2):
        run = cli.run("+participant=S1", f"day={day}", *SHORT)
        assert run.returncode == 0, run.stderr
    for pid in ("S2", "S3"):
        # a chunk per second of samples, as in the lab: the kill cuts a trial's samples
        killed = cli.run(f"+participant={pid}", "day=1", *SHORT, HILO_CRASH_AT=KILL_AT,
                         HILO_RECORDING_PACE_S="0")
        assert killed.returncode == -9, killed.stderr
    run = cli.run("+participant=S3", "day=1", *SHORT)
    assert run.returncode == 0, run.stderr
    return cli


@pytest.fixture(scope="module")
def exported(study: CLI) -> dict[str, tuple[Path, Run]]:
    """Each format of the whole study, exported once (and the data folder's snapshot
    before, checked after)."""
    before = snapshot(study.data)
    out = {}
    for fmt in ("bids", "opensim", "csv"):
        run = export(study.cwd, fmt, "data/quick")
        assert run.returncode == 0, run.stderr
        out[fmt] = (study.cwd / "export" / f"quick-{fmt}", run)
    assert snapshot(study.data) == before
    return out


def snapshot(folder: Path) -> dict[str, tuple[int, int, str]]:
    """Every file and folder under ``folder``: size, mtime, content hash."""
    found = {}
    for path in sorted(folder.rglob("*")):
        digest = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else "dir"
        found[str(path.relative_to(folder))] = (path.stat().st_size, path.stat().st_mtime_ns,
                                               digest)
    return found


def completed_steps(root: Path) -> list[tuple[str, int]]:
    return [(e["step"], e["attempt"]) for e in read_journal(root / "journal.jsonl").events
            if e["event"] == EventName.trial_completed]


# -- plain readers of each format ------------------------------------------------------
def read_storage(path: Path) -> tuple[dict[str, str], list[str], np.ndarray]:
    """An OpenSim storage file (.mot/.sto): the header's key=value lines (and its name),
    the column labels and the table, read by hand."""
    lines = path.read_text().splitlines()
    end = lines.index("endheader")
    header = {"name": lines[0]}
    for line in lines[1:end]:
        key, _, value = line.partition("=")
        header[key] = value
    labels = lines[end + 1].split("\t")
    table = np.array([[float(v) for v in line.split("\t")] for line in lines[end + 2:]])
    return header, labels, table.reshape(len(lines) - end - 2, len(labels))


def read_tsv(path: Path, delimiter: str = "\t") -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh, delimiter=delimiter))


def read_csv(path: Path) -> list[dict[str, str]]:
    return read_tsv(path, ",")


def read_motion(path: Path) -> np.ndarray:
    """A BIDS ``_motion.tsv``: no header, ``n/a`` for a missing value."""
    return np.array([[np.nan if v == "n/a" else float(v) for v in line.split("\t")]
                     for line in path.read_text().splitlines()])


# -- BIDS -------------------------------------------------------------------------------
def validator() -> list[str]:
    name = "bids-validator-deno"
    script = Path(sys.executable).with_name(name)
    found = str(script) if script.exists() else shutil.which(name)
    if found is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("bids-validator-deno is not installed, but CI must run the BIDS "
                        "validator (the test extra installs it)")
        pytest.skip('needs bids-validator-deno (pip install ".[test]")')
    return [found]


@pytest.mark.slow
def test_bids_dataset_passes_the_validator(exported: dict[str, tuple[Path, Run]]) -> None:
    out, _ = exported["bids"]
    done = subprocess.run([*validator(), "--format", "json", "--max-rows", "-1", str(out)],
                          capture_output=True, text=True, timeout=300, check=False)
    issues = json.loads(done.stdout)["issues"]["issues"]
    errors = [f"{i['code']} {i.get('subCode')} {i.get('location')}" for i in issues
              if i["severity"] == "error"]
    assert errors == [] and done.returncode == 0, errors
    summary = json.loads(done.stdout)["summary"]
    assert sorted(summary["subjects"]) == ["S1", "S2", "S3"] and summary["modalities"] == ["motion"]


@pytest.mark.slow
def test_bids_layout_and_participants(exported: dict[str, tuple[Path, Run]]) -> None:
    out, _ = exported["bids"]
    description = json.loads((out / "dataset_description.json").read_text())
    assert description["DatasetType"] == "raw" and description["BIDSVersion"]
    assert [r["participant_id"] for r in read_tsv(out / "participants.tsv")] == [
        "sub-S1", "sub-S2", "sub-S3"]
    motion = sorted(p.relative_to(out).as_posix() for p in out.rglob("*_motion.tsv"))
    assert motion == [
        "sub-S1/ses-day1/motion/sub-S1_ses-day1_task-quick_tracksys-sim_run-1_motion.tsv",
        "sub-S1/ses-day2/motion/sub-S1_ses-day2_task-quick_tracksys-sim_run-1_motion.tsv",
        "sub-S2/ses-day1/motion/sub-S2_ses-day1_task-quick_tracksys-sim_run-1_motion.tsv",
        "sub-S3/ses-day1/motion/sub-S3_ses-day1_task-quick_tracksys-sim_run-1_motion.tsv",
        "sub-S3/ses-day1/motion/sub-S3_ses-day1_task-quick_tracksys-sim_run-2_motion.tsv"]
    scans = read_tsv(out / "sub-S3" / "ses-day1" / "sub-S3_ses-day1_scans.tsv")
    assert [s["hilo_recording"] for s in scans] == ["recordings/d1-session01.mcap",
                                                     "recordings/d1-session02.mcap"]


@pytest.mark.slow
@pytest.mark.parametrize("pid", ["S1", "S2", "S3"])
def test_bids_samples_and_events_round_trip(study: CLI, exported: dict[str, tuple[Path, Run]],
                                            pid: str) -> None:
    """Every run's samples are the recording's, trial after trial, and its events are the
    journal's trial starts at the times the recording gave them."""
    out, _ = exported["bids"]
    root = study.participant(pid, "quick")
    journal = read_journal(root / "journal.jsonl").events
    for number, path in enumerate(list_recordings(root), start=1):
        day = int(path.name[1])
        folder = out / f"sub-{pid}" / f"ses-day{day}" / "motion"
        run = 1 if pid == "S1" else number
        motion = read_motion(folder / f"sub-{pid}_ses-day{day}_task-quick_tracksys-sim_"
                                      f"run-{run}_motion.tsv")
        channels = [r["name"] for r in read_tsv(next(folder.glob(f"*run-{run}_channels.tsv")))]
        assert motion.shape[1] == len(channels) and channels[0] == "latency"
        events = read_tsv(folder / f"sub-{pid}_ses-day{day}_task-quick_run-{run}_events.tsv")
        trials = [e for e in events if e["trial_type"] not in ("break", "pause")]
        # the journal's trial starts that this recording holds, in order
        recorded = {m.data["seq"]: m.log_time_ns for m in iter_events(path)}
        starts = [e for e in journal if e["event"] == EventName.trial_started
                  and e["seq"] in recorded]
        assert [(t["step"], int(t["attempt"])) for t in trials] == [
            (e["step"], e["attempt"]) for e in starts]
        assert [int(t["journal_seq"]) for t in trials] == [e["seq"] for e in starts]
        first = load_trial(root, starts[0]["step"], starts[0]["attempt"]).log_time_ns[0]
        assert [float(t["onset"]) for t in trials] == [
            (recorded[e["seq"]] - first) / 1e9 for e in starts]
        row = 0
        for t in trials:
            trial = load_trial(root, t["step"], int(t["attempt"]))
            n = int(t["n_samples"])
            assert n == len(trial) > 0
            block = motion[row:row + n]
            col = {name: block[:, k] for k, name in enumerate(channels)}
            assert np.array_equal(col["trial_time"], trial.time_s)
            assert col["latency"][0] == float(t["onset"]) + trial.time_s[0]
            assert np.array_equal(col["gait_phase"], trial.phase, equal_nan=True)
            for k, name in enumerate(("left_hip", "left_knee", "right_hip", "right_knee")):
                assert np.array_equal(col[f"angle_{name}"], trial.angle.reshape(n, 4)[:, k])
                assert np.array_equal(col[f"torque_{name}"], trial.torque.reshape(n, 4)[:, k])
            if t["status"] == "completed":
                assert float(t["cost"]) == trial.cost["total"]
            row += n
        assert row == len(motion)


# -- OpenSim ----------------------------------------------------------------------------
@pytest.mark.slow
def test_opensim_angles_and_torques_round_trip(study: CLI,
                                               exported: dict[str, tuple[Path, Run]]) -> None:
    out, _ = exported["opensim"]
    root = study.participant("S1", "quick")
    steps = completed_steps(root)
    assert len(steps) > 20
    for step, attempt in steps:
        trial = load_trial(root, step, attempt)
        stem = out / "S1" / step.replace("/", "-")
        header, labels, table = read_storage(stem.with_suffix(".mot"))
        n = len(trial)
        assert header["version"] == "1" and header["inDegrees"] == "yes"
        assert int(header["nRows"]) == n == len(table)
        assert int(header["nColumns"]) == len(labels) == 5
        assert labels == ["time", "hip_flexion_l", "knee_angle_l", "hip_flexion_r",
                          "knee_angle_r"]
        assert np.array_equal(table[:, 0], trial.time_s)
        assert np.array_equal(table[:, 1:], np.degrees(trial.angle.reshape(n, 4)))
        header, labels, table = read_storage(Path(f"{stem}_torques.sto"))
        assert header["inDegrees"] == "no" and labels[1] == "hip_flexion_l_moment"
        assert np.array_equal(table[:, 1:], trial.torque.reshape(n, 4))


# -- tidy CSV ---------------------------------------------------------------------------
@pytest.mark.slow
def test_csv_one_row_per_sample_with_units(study: CLI,
                                           exported: dict[str, tuple[Path, Run]]) -> None:
    out, _ = exported["csv"]
    root = study.participant("S1", "quick")
    for step, attempt in completed_steps(root)[:6]:
        trial = load_trial(root, step, attempt)
        rows = read_csv(out / "S1" / f"{step.replace('/', '-')}.csv")
        assert len(rows) == len(trial)
        assert {r["step"] for r in rows} == {step} and {r["participant"] for r in rows} == {"S1"}
        column = {k: np.array([float(r[k]) if r[k] else np.nan for r in rows])
                  for k in rows[0] if k not in ("participant", "step")}
        assert np.array_equal(column["time_s"], trial.time_s)
        assert [int(r["log_time_ns"]) for r in rows] == trial.log_time_ns.tolist()
        assert np.array_equal(column["phase"], trial.phase, equal_nan=True)
        assert np.array_equal(column["angle_right_knee_rad"], trial.angle[:, 1, 1])
        assert np.array_equal(column["torque_left_hip_nm"], trial.torque[:, 0, 0])
        assert np.array_equal(column["tracking_error_right_hip_rad"],
                              trial.tracking_error[:, 1, 0])
        assert set(column["stiffness_right_hip_nm_per_rad"]) == {trial.stiffness[1, 0]}
    index = read_csv(out / "index.csv")
    assert {(r["step"], int(r["attempt"])) for r in index if r["participant"] == "S1"} == set(
        completed_steps(root))


# -- a killed session --------------------------------------------------------------------
@pytest.mark.slow
def test_a_killed_session_exports_what_it_holds_and_says_what_is_missing(
        study: CLI, exported: dict[str, tuple[Path, Run]]) -> None:
    _, run = exported["csv"]
    out, _ = exported["csv"]
    notes = [line for line in run.stderr.splitlines() if line.startswith("hilo-export: note:")]
    assert notes == run.stderr.splitlines()  # notes only, no traceback
    assert any("S2/recordings/d1-session01.mcap: no summary" in n for n in notes)
    cut = [n for n in notes if n.startswith("hilo-export: note: S2 ") and "stops" in n]
    assert len(cut) == 1 and "d1/bout1/trial2 attempt 1" in cut[0]
    index = [r for r in read_csv(out / "index.csv") if r["participant"] == "S2"]
    assert [r["status"] for r in index] == ["completed", "completed", "incomplete"]
    assert "stops" in index[-1]["missing"] and index[0]["missing"] == ""
    partial = load_trial(study.participant("S2", "quick"), "d1/bout1/trial2")
    with open(out / "S2" / "d1-bout1-trial2.csv", newline="") as fh:
        assert sum(1 for _ in fh) - 1 == len(partial) > 0
    # S3 resumed: the killed attempt is aborted and kept beside the completed re-run
    s3 = sorted(p.name for p in (out / "S3").glob("d1-bout1-trial2*"))
    assert s3 == ["d1-bout1-trial2-attempt1-aborted.csv", "d1-bout1-trial2.csv"]


@pytest.mark.slow
def test_a_recording_cut_mid_chunk_exports_as_far_as_it_reads(study: CLI,
                                                               tmp_path: Path) -> None:
    """A file torn anywhere (a power cut mid-write): the whole chunks before the cut are
    exported; the trials the journal completed after it are named as missing."""
    root = tmp_path / "data" / "quick" / "S1"
    shutil.copytree(study.participant("S1", "quick"), root)
    path = root / "recordings" / "d2-session02.mcap"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])  # mid-way through day 2, mid-chunk
    done = export(tmp_path, "csv", str(root), "--out", str(tmp_path / "out"))
    assert done.returncode == 0, done.stderr
    notes = done.stderr.splitlines()
    assert any("d2-session02.mcap: no summary" in n for n in notes)
    lost = [n for n in notes if "completed in the journal but in no recording" in n]
    index = read_csv(tmp_path / "out" / "index.csv")
    day2 = [r for r in index if r["day"] == "2"]
    assert day2 and lost and len(day2) + len(lost) >= len(
        [s for s in completed_steps(root) if s[0].startswith("d2/")])
    for r in index:
        trial = load_trial(root, r["step"], int(r["attempt"]))
        assert int(r["n_samples"]) == len(trial) and r["status"] == trial.status


def test_recordings_of_format_1_export_alike(tmp_path: Path) -> None:
    """A participant recorded by the release before (``/joints`` blocks)."""
    root = tmp_path / "data" / "old" / "S1"
    shutil.copytree(Path(__file__).parent / "fixtures" / "recording-v1" / "S1", root)
    (root / "journal.jsonl").write_bytes(b"")
    done = export(tmp_path, "csv", str(root), "--out", str(tmp_path / "out"))
    assert done.returncode == 0, done.stderr
    index = read_csv(tmp_path / "out" / "index.csv")
    assert len(index) >= 2
    for r in index:
        trial = load_trial(root, r["step"], int(r["attempt"]))
        rows = read_csv(tmp_path / "out" / r["files"])
        assert len(rows) == len(trial) == int(r["n_samples"]) > 0
        assert np.array_equal([float(x["angle_left_hip_rad"]) for x in rows],
                              trial.angle[:, 0, 0])


@pytest.mark.slow
def test_an_output_folder_that_cannot_be_made_is_exit_4(study: CLI, tmp_path: Path) -> None:
    (tmp_path / "file").write_text("in the way")
    done = export(tmp_path, "csv", str(study.participant("S1", "quick")), "--out",
                  str(tmp_path / "file" / "out"))
    assert done.returncode == 4 and done.stderr.count("\n") == 1, done.stderr
    assert done.stderr.startswith("hilo-export: storage error: ") and "file" in done.stderr


# -- the command's mistakes ------------------------------------------------------------
def one_line_error(run: Run, *words: str) -> None:
    assert run.returncode == 2, run
    assert run.stdout == "" and run.stderr.count("\n") == 1, run.stderr
    assert run.stderr.startswith("hilo-export: error: ") and "Traceback" not in run.stderr
    for word in words:
        assert word in run.stderr, run.stderr


@pytest.mark.slow
def test_mistakes_are_one_line_and_exit_2(study: CLI, tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "unrecorded" / "P1").mkdir(parents=True)  # as after record=false
    (tmp_path / "unrecorded" / "P1" / "journal.jsonl").write_bytes(b"")
    one_line_error(export(tmp_path, "parquet", str(study.data / "quick")), "parquet")
    one_line_error(export(tmp_path, "bids", str(tmp_path / "nowhere")), "no such folder")
    one_line_error(export(tmp_path, "bids", str(tmp_path / "empty")), "empty folder")
    one_line_error(export(tmp_path, "opensim", str(tmp_path / "unrecorded")),
                   "nothing to export", "P1: no recordings")
    one_line_error(export(tmp_path, "bids", str(study.data / "quick"), "--out",
                          str(study.data / "quick" / "S1" / "bids")), "overlaps the data")
    one_line_error(export(tmp_path, "csv", str(study.data / "quick"), "--participants", "S9"),
                   "S9")
    one_line_error(export(tmp_path), "required")
    assert not (tmp_path / "export").exists()


@pytest.mark.slow
def test_a_non_empty_output_folder_is_replaced_only_with_force(study: CLI,
                                                               tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    source = str(study.participant("S1", "quick"))
    one_line_error(export(tmp_path, "opensim", source, "--out", str(out)), "--force")
    assert [p.name for p in out.iterdir()] == ["mine.txt"]
    done = export(tmp_path, "opensim", source, "--out", str(out), "--force")
    assert done.returncode == 0, done.stderr
    assert not (out / "mine.txt").exists() and (out / "index.csv").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no partial folder left
    default = export(tmp_path, "csv", source)
    assert default.returncode == 0 and (tmp_path / "export" / "quick-S1-csv" / "S1").is_dir()


def test_help_names_every_format_and_exit_code(tmp_path: Path) -> None:
    done = export(tmp_path, "--help")
    assert done.returncode == 0
    for word in ("bids", "opensim", "csv", "--force", "--out", "exit codes"):
        assert word in done.stdout
