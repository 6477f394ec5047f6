"""Bad input: a one-line reason, a non-zero exit, no traceback, no data touched."""

from __future__ import annotations

import pytest

from tests.conftest import CLI


def assert_user_error(run, *needles: str) -> None:
    assert run.returncode != 0, run.stdout + run.stderr
    assert "Traceback" not in run.stderr, run.stderr
    for needle in needles:
        assert needle in run.stderr, run.stderr


def test_no_participant_lists_the_ids(cli: CLI) -> None:
    run = cli.run("day=1")
    assert_user_error(run, "+participant=ID", "S1, S2, S3, S4, S5, S6")
    assert run.returncode == 2
    assert not cli.data.exists()


def test_unknown_participant_names_the_available_ones(cli: CLI) -> None:
    run = cli.run("+participant=S9")
    assert_user_error(run, "unknown participant 'S9'", "S1, S2")
    assert run.returncode == 2
    assert not cli.data.exists()


@pytest.mark.parametrize(("override", "needle"), [
    ("optimizer.popsize=1", "optimizer.popsize must be ≥ 2"),
    ("optimizer.lower=[-5,0]", "optimizer.lower[0] must be ≥ 0"),
    ("cost.w_effort=heavy", "cost.w_effort"),
    ("day=3", "day must be between 1 and protocol.days=2"),
    ("protocol.optimisation.discard_s=90", "protocol.optimisation.discard_s"),
    ("controller.dead_band_deg=-1", "controller.dead_band_deg"),
    ("participant.model=nope", "participant.model must be 'tracking' or 'guidance'"),
    ("+cost.unknown_key=1", "unknown_key"),
    ("device=nonexistent", "unknown device 'nonexistent' (available: "),
    ("optimizer.foo=1", "unknown key optimizer.foo (optimizer has: name, preset"),
    ("protocol.optimisation.trial_x=2", "unknown key protocol.optimisation.trial_x"),
    ("optimizer.name=bayes", "optimizer.name must be one of cmaes, cmaes_noise, surrogate"),
    ("optimizer=pycma_noise optimizer.reevaluations=5", "optimizer.reevaluations"),
])
def test_bad_values_name_the_key(cli: CLI, override: str, needle: str) -> None:
    run = cli.run("+participant=S1", *override.split())
    assert_user_error(run, needle)
    assert not cli.data.exists()


def test_day_two_first_is_refused(cli: CLI) -> None:
    run = cli.run("+participant=S1", "day=2")
    assert_user_error(run, "day 2 cannot start", "day 1 is not complete", "day=1")
    assert run.returncode == 2
    assert not cli.data.exists()


def test_malformed_yaml_in_a_config_dir(cli: CLI) -> None:
    lab = cli.cwd / "mylab" / "participant"
    lab.mkdir(parents=True)
    (lab / "P1.yaml").write_text("id: P1\ntrained_leg: [right\n")
    run = cli.run("--config-dir", str(cli.cwd / "mylab"), "+participant=P1")
    assert_user_error(run, "P1")
    assert not cli.data.exists()


def test_reference_path_csv_with_one_column(cli: CLI) -> None:
    csv = cli.cwd / "path.csv"
    csv.write_text("hip\n1\n2\n3\n4\n")
    run = cli.run("+participant=S1", "path=csv", f"path.csv_file={csv}")
    assert_user_error(run, str(csv), "'knee'")
    assert not cli.data.exists()


def test_missing_reference_path_file(cli: CLI) -> None:
    run = cli.run("+participant=S1", "path=csv", "path.csv_file=nowhere.csv")
    assert_user_error(run, "nowhere.csv", "not found")


def test_wrong_type_in_a_participant_file(cli: CLI) -> None:
    lab = cli.cwd / "mylab" / "participant"
    lab.mkdir(parents=True)
    (lab / "P2.yaml").write_text("id: P2\ntrained_leg: middle\nseed: 3\n")
    run = cli.run("--config-dir", str(cli.cwd / "mylab"), "+participant=P2")
    assert_user_error(run, "participant.trained_leg", "middle")


def test_a_schema_key_the_chosen_file_does_not_list_can_be_set(cli: CLI) -> None:
    # optimizer=paper's file has no surrogate_after; Hydra alone would refuse the override
    run = cli.run("+participant=S1", "protocol=quick", "optimizer=paper",
                  "optimizer.surrogate_after=2", "mode=plan")
    assert run.returncode == 0, run.stderr
