"""A lab's reference path file: found, pinned for the study, and plausible in degrees.

Real CLI processes for what an operator meets (a study begun in one folder and resumed
from another, a changed or missing file, a file in radians); in-process for the pieces.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hilo_protocol.config.load import check_ranges
from hilo_protocol.config.path_file import (
    PathFile,
    file_sha256,
    journaled_path_file,
    locate,
    pin_path_file,
)
from hilo_protocol.config.schema import PathSource, ReferencePathConfig
from hilo_protocol.engine.drift import optimisation_settings
from hilo_protocol.errors import UserError
from hilo_protocol.reference_path import (
    MAX_ABS_ANGLE_DEG,
    MIN_RANGE_OF_MOTION_DEG,
    NORMATIVE_FOURIER,
    check_degrees,
    load_path_csv,
    path_from_fourier,
)
from hilo_protocol.storage.journal import encode_event, read_journal
from tests.conftest import CLI
from tests.test_validation import SHIPPED, validated, write_csv

FIXTURE = Path(__file__).parent / "fixtures" / "normative_cycle.csv"
STUDY = ("protocol=quick", "path=csv", "record=false")


def normative_deg(rows: int = 1000) -> np.ndarray:
    return np.degrees(path_from_fourier(NORMATIVE_FOURIER, rows).points)


def files_of(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` and its bytes (to show nothing was written)."""
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def assert_one_line_refusal(run, *needles: str) -> None:
    assert run.returncode == 2, run.stdout + run.stderr
    assert "Traceback" not in run.stderr, run.stderr
    assert len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert run.stderr.startswith("hilo-protocol: error: "), run.stderr
    for needle in needles:
        assert needle in run.stderr, run.stderr


def session_starts(journal: Path) -> list[dict]:
    return [e for e in read_journal(journal).events if e["event"] == "session_started"]


class Lab:
    """Two folders of one lab PC: ``a`` holds the path file, ``b`` does not."""

    def __init__(self, root: Path) -> None:
        self.a, self.b = CLI(root / "a"), CLI(root / "b")
        self.a.cwd.mkdir()
        self.b.cwd.mkdir()
        self.data = root / "data"
        self.csv = self.a.cwd / "lab-path-P02.csv"
        self.csv.write_bytes(FIXTURE.read_bytes())

    def run(self, where: CLI, *args: str, **env: str):
        return where.run("+participant=S2", *STUDY, "path.csv_file=lab-path-P02.csv",
                         f"data_dir={self.data}", *args, **env)

    @property
    def folder(self) -> Path:
        return self.data / "quick" / "S2"

    def start_and_crash(self) -> None:
        """Day 1 begun in folder a, killed (as by a power cut) after its 3rd trial."""
        run = self.run(self.a, HILO_CRASH_AT="journal.after.trial_completed:3")
        assert run.returncode == -9, run.stderr
        assert (self.folder / "journal.jsonl").exists()


@pytest.fixture
def lab(tmp_path: Path) -> Lab:
    return Lab(tmp_path)


# -- item 8: a relative path, pinned -----------------------------------------------------


def test_a_relative_path_begun_in_one_folder_resumes_from_another(lab: Lab) -> None:
    lab.start_and_crash()
    first = session_starts(lab.folder / "journal.jsonl")[0]["path_file"]
    assert first == {"typed": "lab-path-P02.csv", "file": str(lab.csv.resolve()),
                     "sha256": file_sha256(lab.csv)}
    copy1 = (lab.folder / "sessions" / "d1-session01.yaml").read_text()
    assert f"csv_file: {lab.csv.resolve()}" in copy1  # the resolved config, absolute

    run = lab.run(lab.b)  # folder b has no such file: the journaled one is used
    assert run.returncode == 0, run.stderr
    events = read_journal(lab.folder / "journal.jsonl").events
    assert any(e["event"] == "day_completed" and e["day"] == 1 for e in events)
    assert not any(e["event"] == "config_change_accepted" for e in events)
    assert session_starts(lab.folder / "journal.jsonl")[-1]["path_file"] == first


def test_a_changed_or_missing_file_is_refused_naming_it(lab: Lab) -> None:
    lab.start_and_crash()
    before = files_of(lab.folder)
    lab.csv.write_text(lab.csv.read_text() + "35.71,5.22\n")  # same cycle, other bytes
    run = lab.run(lab.b)
    assert_one_line_refusal(run, f"reference path {lab.csv.resolve()} changed since S2's "
                                 "study began", "accept_config_change=true")
    run = lab.run(lab.a, "mode=plan")  # from its own folder too, and in a plan
    assert_one_line_refusal(run, str(lab.csv.resolve()), "changed")
    assert files_of(lab.folder) == before

    moved = lab.b.cwd / lab.csv.name
    lab.csv.rename(moved)
    run = lab.run(lab.b)  # not found where the study found it, though b has one now
    assert_one_line_refusal(run, f"reference path file not found: {lab.csv.resolve()}",
                            "path.csv_file=lab-path-P02.csv")
    assert files_of(lab.folder) == before

    run = lab.run(lab.b, "mode=plan", f"path.csv_file={moved}", "accept_config_change=true")
    assert run.returncode == 0, run.stderr  # the lab may say where it is now


def test_a_file_not_found_names_the_folders_searched(tmp_path: Path) -> None:
    cli, lab_dir = CLI(tmp_path / "run"), tmp_path / "mylab"
    cli.cwd.mkdir()
    (lab_dir / "participant").mkdir(parents=True)
    run = cli.run("--config-dir", str(lab_dir), "+participant=S1", *STUDY,
                  "path.csv_file=lab-path-P02.csv")
    assert_one_line_refusal(run, "reference path file not found: lab-path-P02.csv",
                            f"looked in {cli.cwd}, {lab_dir}")
    assert not cli.data.exists()

    (lab_dir / "lab-path-P02.csv").write_bytes(FIXTURE.read_bytes())  # in the config dir
    run = cli.run("--config-dir", str(lab_dir), "+participant=S1", *STUDY,
                  "path.csv_file=lab-path-P02.csv", "mode=plan")
    assert run.returncode == 0, run.stderr
    assert not cli.data.exists()


def _as_before_pinning(journal: Path) -> None:
    """Rewrite a journal as versions before pinning wrote it: no ``path_file``."""
    lines = []
    for event in read_journal(journal).events:
        event.pop("path_file", None)
        lines.append(encode_event(event))
    journal.write_bytes(b"".join(lines))


@pytest.mark.slow
def test_a_journal_of_a_relative_path_keeps_resuming_from_its_folder(lab: Lab) -> None:
    lab.start_and_crash()
    _as_before_pinning(lab.folder / "journal.jsonl")
    before = files_of(lab.folder)

    run = lab.run(lab.b)  # what it recorded is relative to folder a
    assert_one_line_refusal(run, "reference path file not found: lab-path-P02.csv",
                            f"looked in {lab.b.cwd}")
    assert files_of(lab.folder) == before

    # From folder a it resumes — and bounds it did not know are no configuration change.
    run = lab.run(lab.a, "path.min_range_of_motion_deg.hip=2", "path.max_abs_angle_deg=170")
    assert run.returncode == 0, run.stderr
    events = read_journal(lab.folder / "journal.jsonl").events
    assert any(e["event"] == "day_completed" and e["day"] == 1 for e in events)
    assert not any(e["event"] == "config_change_accepted" for e in events)
    # pinned now: day 2 runs from folder b
    assert session_starts(lab.folder / "journal.jsonl")[-1]["path_file"]["file"] == \
        str(lab.csv.resolve())
    run = lab.run(lab.b, "day=2", "mode=plan")
    assert run.returncode == 0, run.stderr


def test_the_new_path_keys_are_not_settings_of_the_optimisation() -> None:
    app = validated(SHIPPED[5])
    before = optimisation_settings(app, path_from_fourier(NORMATIVE_FOURIER, 100))
    changed = copy.deepcopy(app)
    changed.path.min_range_of_motion_deg.hip = 1.0
    changed.path.max_abs_angle_deg = 90.0
    assert optimisation_settings(changed, path_from_fourier(NORMATIVE_FOURIER, 100)) == before
    assert not [k for k in before if k.startswith("path.") and k != "path.points_sha256"]


def _csv_config(name: str) -> ReferencePathConfig:
    return ReferencePathConfig(name="csv", source=PathSource.csv, csv_file=name)


def test_locate_tries_each_folder_in_turn(tmp_path: Path) -> None:
    first, second = tmp_path / "first", tmp_path / "second"
    first.mkdir()
    second.mkdir()
    (second / "p.csv").write_text("x")
    assert locate("p.csv", [first, second]) == (second / "p.csv").resolve()
    (first / "p.csv").write_text("y")
    assert locate("p.csv", [first, second]) == (first / "p.csv").resolve()
    assert locate(str(second / "p.csv"), []) == second / "p.csv"  # absolute: as given
    with pytest.raises(UserError, match=rf"not found: q\.csv \(looked in {first}, {second};"):
        locate("q.csv", [first, second])


def test_a_pin_is_the_journaled_file_whatever_the_folders(tmp_path: Path) -> None:
    file = tmp_path / "p.csv"
    file.write_bytes(FIXTURE.read_bytes())
    pin = pin_path_file(_csv_config("p.csv"), None, "P1", folders=[tmp_path])
    assert pin == PathFile("p.csv", str(file.resolve()), file_sha256(file))
    assert pin_path_file(_csv_config("p.csv"), pin, "P1", folders=[]) == pin
    assert pin_path_file(_csv_config(pin.file), pin, "P1", folders=[]).file == pin.file
    fourier = ReferencePathConfig(name="normative")
    assert pin_path_file(fourier, pin, "P1") is None

    file.write_text("hip,knee\n")
    with pytest.raises(UserError, match="changed since P1's study began"):
        pin_path_file(_csv_config("p.csv"), pin, "P1", folders=[])
    accepted = pin_path_file(_csv_config("p.csv"), pin, "P1", accept_change=True, folders=[])
    assert accepted is not None and accepted.sha256 == file_sha256(file) != pin.sha256


def test_the_latest_journaled_pin_counts() -> None:
    old = {"event": "session_started"}  # before pinning
    a = {"event": "session_started", "path_file": {"typed": "p", "file": "/a", "sha256": "1"}}
    b = {"event": "session_started", "path_file": {"typed": "p", "file": "/b", "sha256": "2"}}
    assert journaled_path_file([]) is None
    assert journaled_path_file([old]) is None
    assert journaled_path_file([old, a, {"event": "trial_completed"}, b, old]) == \
        PathFile("p", "/b", "2")
    assert journaled_path_file([{"event": "session_started", "path_file": None}]) is None


# -- item 9: plausible degrees ------------------------------------------------------------


def test_the_normative_path_passes_with_a_wide_margin() -> None:
    d = normative_deg()
    span = np.ptp(d, axis=0)
    assert span == pytest.approx([42.52, 54.92], abs=0.01)  # measured
    assert np.abs(d).max() == pytest.approx(59.13, abs=0.01)
    assert min(span) > 8 * MIN_RANGE_OF_MOTION_DEG  # radians: under 1, refused
    assert np.abs(d).max() < MAX_ABS_ANGLE_DEG / 3
    assert np.ptp(np.radians(d), axis=0).max() < MIN_RANGE_OF_MOTION_DEG / 5
    check_degrees("normative", d[:, 0], d[:, 1])


def test_the_schema_defaults_are_the_loaders() -> None:
    cfg = ReferencePathConfig()
    assert (cfg.min_range_of_motion_deg.hip, cfg.min_range_of_motion_deg.knee) == \
        (MIN_RANGE_OF_MOTION_DEG, MIN_RANGE_OF_MOTION_DEG) == (5.0, 5.0)
    assert cfg.max_abs_angle_deg == MAX_ABS_ANGLE_DEG == 180.0


def test_a_csv_in_radians_is_refused_with_the_unit(tmp_path: Path) -> None:
    d = np.radians(normative_deg(100))
    file = write_csv(tmp_path / "rad.csv", d[:, 0], d[:, 1])
    with pytest.raises(UserError) as refused:
        load_path_csv(file, 200)
    assert str(refused.value) == (
        f"reference path {file}: hip spans 0.74° — is the file in radians? multiply by "
        "180/π (a walking cycle spans tens of degrees; the least accepted is "
        "path.min_range_of_motion_deg.hip=5°)")
    assert load_path_csv(file, 200, min_range_of_motion_deg=(0.0, 0.0)).size == 200


def test_a_knee_too_still_is_named() -> None:
    d = normative_deg(100)
    with pytest.raises(UserError, match=r"x: knee spans 3° — is the file in radians\?"):
        check_degrees("x", d[:, 0], np.linspace(10, 13, 100))
    check_degrees("x", d[:, 0], np.linspace(10, 13, 100), (5.0, 2.0))  # the lab's bound


def test_a_wrapped_angle_is_refused(tmp_path: Path) -> None:
    d = normative_deg(100)
    file = write_csv(tmp_path / "wrapped.csv", np.mod(d[:, 0], 360.0), d[:, 1])
    with pytest.raises(UserError, match=r"hip reaches 359\.\d°, beyond "
                                        r"±path\.max_abs_angle_deg=180°"):
        load_path_csv(file, 200)


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_a_non_finite_angle_is_refused_naming_its_row(tmp_path: Path, value: str) -> None:
    d = normative_deg(20)
    rows = [f"{h:.3f},{k:.3f}" for h, k in d]
    rows[4] = f"{d[4, 0]:.3f},{value}"
    file = tmp_path / "bad.csv"
    file.write_text("hip,knee\n" + "\n".join(rows) + "\n")
    with pytest.raises(UserError, match=rf"row 6, column 'knee' is {value}$"):
        load_path_csv(file, 200)


def test_fourier_coefficients_in_radians_are_refused() -> None:
    from hilo_protocol.config.build import build_reference_path

    app = validated(SHIPPED[0])
    radians = copy.deepcopy(app.path)
    assert radians.fourier is not None
    for joint in ("hip", "knee"):
        h = getattr(radians.fourier, joint)
        h.a0, h.a, h.b = (math.radians(h.a0), [math.radians(x) for x in h.a],
                          [math.radians(x) for x in h.b])
    with pytest.raises(UserError, match=r"^path\.fourier: hip spans 0\.74° — are the "
                                        r"coefficients in radians\? multiply by 180/π"):
        build_reference_path(radians)
    build_reference_path(app.path)


@settings(max_examples=60, deadline=None)
@given(hip_scale=st.floats(0.15, 2.5), knee_scale=st.floats(0.1, 2.0),
       offset=st.floats(-30.0, 30.0))
def test_any_cycle_in_degrees_passes_and_in_radians_is_refused(hip_scale: float,
                                                               knee_scale: float,
                                                               offset: float) -> None:
    # gaits from a sixth of the normative hip range (and a tenth of its knee) to 2.5 times
    d = normative_deg(100)
    hip, knee = d[:, 0] * hip_scale + offset, d[:, 1] * knee_scale
    check_degrees("cycle", hip, knee)
    with pytest.raises(UserError, match="in radians"):
        check_degrees("cycle", np.radians(hip), np.radians(knee))


@pytest.mark.parametrize(("key", "value", "needle"), [
    ("hip", -1.0, "path.min_range_of_motion_deg.hip must be ≥ 0°"),
    ("knee", -0.5, "path.min_range_of_motion_deg.knee must be ≥ 0°"),
    ("max", 0.0, "path.max_abs_angle_deg must be > 0°"),
])
def test_bounds_out_of_range_are_refused(key: str, value: float, needle: str) -> None:
    app = copy.deepcopy(validated(SHIPPED[0]))
    if key == "max":
        app.path.max_abs_angle_deg = value
    else:
        setattr(app.path.min_range_of_motion_deg, key, value)
    with pytest.raises(UserError, match=needle):
        check_ranges(app)


def test_a_radians_csv_is_refused_by_the_cli(cli: CLI) -> None:
    d = np.radians(normative_deg(100))
    write_csv(cli.cwd / "rad.csv", d[:, 0], d[:, 1])
    run = cli.run("+participant=S1", *STUDY, "path.csv_file=rad.csv")
    assert_one_line_refusal(run, f"reference path {cli.cwd / 'rad.csv'}: hip spans 0.74°",
                            "is the file in radians? multiply by 180/π",
                            "path.min_range_of_motion_deg.hip=5°")
    assert not cli.data.exists()
    run = cli.run("+participant=S1", *STUDY, "path.csv_file=rad.csv", "mode=plan",
                  "path.min_range_of_motion_deg.hip=0", "path.min_range_of_motion_deg.knee=0")
    assert run.returncode == 0, run.stderr  # the lab may lower the bound
    assert not cli.data.exists()

