"""Bad input: a one-line reason, a non-zero exit, no traceback, no data touched."""

from __future__ import annotations

from pathlib import Path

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
    ("feedback.colour=red", "unknown key feedback.colour (feedback has: enabled, host"),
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


def assert_refused_in_one_line(cli: CLI, run, *needles: str) -> None:
    """Exit 2, exactly one line on stderr naming the cause, no traceback, nothing written."""
    assert_user_error(run, *needles)
    assert run.returncode == 2, run.stderr
    assert len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert run.stderr.startswith("hilo-protocol: error: "), run.stderr
    assert not cli.data.exists()


@pytest.mark.parametrize(("override", "needle"), [
    ("controller.critical_damping=inf", "controller.critical_damping must be a finite number, "
                                        "got inf"),
    ("controller.torque_limit_nm=inf", "controller.torque_limit_nm must be a finite number"),
    ("device.limits.max_torque_nm=inf", "device.limits.max_torque_nm must be a finite number"),
    ("device.limits.max_stiffness=-inf", "device.limits.max_stiffness must be a finite number"),
    ("cost.w_effort=nan", "cost.w_effort must be a finite number, got nan"),
    ("optimizer.mean0=[200,nan]", "optimizer.mean0[1] must be a finite number"),
    ("path.fourier.hip.a0=inf", "path.fourier.hip.a0 must be a finite number"),
    ("device.options.block_s=inf", "device.options.block_s must be a finite number"),
    ("protocol.optimisation.trial_s=1e12", "protocol.optimisation.trial_s must be > 0 s and "
                                           "≤ 3600 s"),
    ("protocol.optimisation.trial_s=0.004 protocol.optimisation.discard_s=0",
     "protocol.optimisation.trial_s must be ≥ 0.02 s: the cost needs at least 2 samples"),
    ("protocol.validation.trial_s=15.01", "protocol.validation.trial_s must be ≥ 15.02 s"),
    ("protocol.final.trial_s=7200", "protocol.final.trial_s must be > 0 s and ≤ 3600 s"),
    ("protocol.familiarisation.duration_s=0", "protocol.familiarisation.duration_s"),
    ("protocol.optimisation.break_s=1e6", "protocol.optimisation.break_s must be between 0 "
                                          "(none) and 86400 s"),
    ("protocol.validation.break_between_rounds_s=inf",
     "protocol.validation.break_between_rounds_s must be a finite number"),
    ("path.max_closing_gap_deg=-1", "path.max_closing_gap_deg must be ≥ 0"),
])
def test_non_finite_and_out_of_bounds_numbers_are_one_line(cli: CLI, override: str,
                                                           needle: str) -> None:
    run = cli.run("+participant=S1", *override.split())
    assert_refused_in_one_line(cli, run, needle)


def test_a_path_csv_that_does_not_close_is_refused(cli: CLI) -> None:
    csv = cli.cwd / "open.csv"  # a straight line: 40° (hip) and 60° (knee) end to end
    csv.write_text("hip,knee\n" + "".join(f"{i * 40 / 49:.3f},{i * 60 / 49:.3f}\n"
                                          for i in range(50)))
    run = cli.run("+participant=S1", "path=csv", f"path.csv_file={csv}")
    assert_refused_in_one_line(cli, run, str(csv), "does not close",
                               "40.0° (hip) and 60.0° (knee)", "path.max_closing_gap_deg=10°")
    run = cli.run("+participant=S1", "path=csv", f"path.csv_file={csv}", "mode=plan")
    assert_refused_in_one_line(cli, run, str(csv), "does not close")
    run = cli.run("+participant=S1", "path=csv", f"path.csv_file={csv}", "mode=plan",
                  "path.max_closing_gap_deg=60")
    assert run.returncode == 0, run.stderr  # the lab may allow it


@pytest.mark.parametrize("overrides", [
    (), ("protocol=quick",), ("device=exo_h3",), ("optimizer=surrogate",),
    ("path=csv", "path.csv_file={fixtures}/normative_cycle.csv"),
])
def test_the_shipped_configs_still_pass(cli: CLI, overrides: tuple[str, ...]) -> None:
    fixtures = Path(__file__).parent / "fixtures"
    run = cli.run("+participant=S1", "mode=plan",
                  *(o.format(fixtures=fixtures) for o in overrides))
    assert run.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr


def test_the_shortest_trial_runs_and_is_scored(cli: CLI) -> None:
    # the minimum validation allows (2 kept samples) runs a whole bout to the end
    run = cli.run("+participant=S1", "protocol=quick", "protocol.days=1",
                  "protocol.sequence=[optimisation]", "protocol.optimisation.bouts_per_day=1",
                  "protocol.optimisation.trial_s=5.02", "protocol.optimisation.discard_s=5",
                  "protocol.validation.conditions=[baseline]", "record=false",
                  "console=plain")
    assert run.returncode == 0, run.stderr
    rows = (cli.participant("S1", "quick") / "trials.csv").read_text().splitlines()
    assert len(rows) == 1 + 7  # header and one bout of λ = 7 trials
