"""The CAN driver's profile: options, message database, ids; and whole days over CAN."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from hilo_protocol.drivers import available_drivers, driver_class
from hilo_protocol.drivers.can.driver import CanExoskeleton
from hilo_protocol.drivers.can.layout import Layout
from hilo_protocol.drivers.can.options import parse_options
from hilo_protocol.errors import UserError
from hilo_protocol.resources import devices_dir
from hilo_protocol.storage.journal import read_journal
from tests.can_helpers import can_context, command, limits, merge, profile
from tests.conftest import CLI, Run

#: A short day of the quick protocol (trials of a few seconds).
SHORT = ["protocol=quick", "protocol.familiarisation.duration_s=4",
         "protocol.optimisation.trial_s=3", "protocol.optimisation.discard_s=1",
         "protocol.validation.trial_s=3", "protocol.validation.discard_s=1",
         "protocol.final.trial_s=3", "protocol.final.discard_s=1"]


def options(**extra: Any) -> dict[str, Any]:
    return merge(profile()["options"], extra)


# -- options and the message database ----------------------------------------------------
@pytest.mark.parametrize(("extra", "key"), [
    ({"bogus": 1}, "device.options.bogus"),
    ({"bitrate": "fast"}, "device.options.bitrate"),
    ({"joints": {"left_elbow": 1}}, "device.options.joints.left_elbow"),
    ({"joints": {"left_hip": 500}}, "device.options.joints.left_hip"),
    ({"messages": {"joint_state": None}}, "device.options.messages.joint_state"),
    ({"messages": {"fault": {"id": "0xZZ"}}}, "device.options.messages.fault.id"),
    ({"messages": {"sync": None}, "pacing": "lockstep"}, "device.options.pacing"),
    ({"signals": {"joint_state": {"angle": None}}}, "device.options.signals.joint_state.angle"),
    ({"signals": {"joint_state": {"speed": "V"}}}, "device.options.signals.joint_state.speed"),
    ({"simulated_firmware": {"faults": {"drop": 2}}},
     "device.options.simulated_firmware.faults.drop"),
    ({"simulated_firmware": {"command_timeout_s": 0}},
     "device.options.simulated_firmware.command_timeout_s"),
    ({"heartbeat_timeout_s": 0.05}, "device.options.heartbeat_timeout_s"),
    ({"pacing": "fast"}, "device.options.pacing"),
])
def test_a_bad_option_names_its_key(extra: dict[str, Any], key: str) -> None:
    with pytest.raises(UserError, match=key.replace(".", r"\.")):
        parse_options(options(**extra), 100.0)


@pytest.mark.parametrize(("extra", "key"), [
    ({"database": "nope.dbc"}, "device.options.database"),
    ({"messages": {"joint_state": {"name": "Nope"}}}, "device.options.messages.joint_state.name"),
    ({"signals": {"torque_command": {"torque": "Nope"}}},
     "device.options.signals.torque_command.torque"),
    ({"messages": {"control": {"id": 0x181}}}, "frame id 0x181 is also used by control"),
])
def test_a_profile_that_does_not_fit_its_database_names_the_key(extra: dict[str, Any], key: str
                                                               ) -> None:
    with pytest.raises(UserError, match=key.replace(".", r"\.")):
        Layout(parse_options(options(**extra), 100.0), limits())


def test_limits_must_fit_what_the_frames_can_carry() -> None:
    parsed = parse_options(options(), 100.0)
    with pytest.raises(UserError, match=r"device\.limits\.max_torque_nm"):
        Layout(parsed, limits(max_torque_nm=400.0))
    with pytest.raises(UserError, match=r"device\.limits\.hip_angle_deg"):
        Layout(parsed, limits(hip_angle_deg=[-40.0, 200.0]))


def test_a_torque_signal_that_cannot_carry_zero_is_refused(tmp_path: Path) -> None:
    text = (devices_dir() / "exo_h3.dbc").read_text().replace(
        ' SG_ Torque : 0|16@1- (0.01,0) [-327.68|327.67] "Nm" EXO',
        ' SG_ Torque : 0|16@1- (0.01,0.005) [-327.675|327.675] "Nm" EXO')
    path = tmp_path / "offset.dbc"
    path.write_text(text)
    with pytest.raises(UserError, match=r"device\.options\.database: TorqueCommand\.Torque "
                       r"cannot carry exactly 0 Nm"):
        Layout(parse_options(options(database=str(path)), 100.0), limits())


def test_real_hardware_needs_real_time_and_rates_are_bounded() -> None:
    cls = driver_class("can")
    real = options(simulated_firmware={"enabled": False})
    with pytest.raises(UserError, match="realtime=true"):
        cls.check_profile(real, limits(), realtime=False, rate_hz=100.0)
    cls.check_profile(real, limits(), realtime=True, rate_hz=1000.0)
    with pytest.raises(UserError, match=r"device\.rate_hz"):
        cls.check_profile(options(), limits(), realtime=False, rate_hz=5000.0)


def test_the_generic_layout_routes_every_joint() -> None:
    layout = Layout(parse_options(options(), 100.0), limits())
    assert "can" in available_drivers()
    assert layout.joint_state.frame_ids == [0x181, 0x182, 0x183, 0x184]
    assert layout.torque_command.frame_ids == [0x201, 0x202, 0x203, 0x204]
    assert layout.route[(0x701, False)] == ("device_heartbeat", None)
    explicit = Layout(parse_options(options(joints={
        "left_hip": {"state_id": 0x281, "command_id": "0x301"}}), 100.0), limits())
    assert explicit.joint_state.frame_ids[0] == 0x281
    assert explicit.torque_command.frame_ids[0] == 0x301
    frames = layout.torque_frames(np.array([[1.5, -2.0], [0.0, 40.0]]), 7, enable=True)
    decoded = [layout.torque_command.decode(f.data) for f in frames]
    assert [d["torque"] for d in decoded] == [1.5, -2.0, 0.0, 40.0]
    assert all(d["counter"] == 7 and d["enable"] == 1 for d in decoded)


# -- another exoskeleton: other ids, another DBC, no code ------------------------------------
def lab_database(tmp_path: Path) -> Path:
    """The generic DBC renamed as a manufacturer might: other names, degrees, big ids."""
    text = (devices_dir() / "exo_h3.dbc").read_text()
    text = text.replace("JointState", "JNT_FB").replace("TorqueCommand", "JNT_CMD")
    text = text.replace(' SG_ Angle : 0|16@1- (0.0001,0) [-3.2768|3.2767] "rad"',
                        ' SG_ POS : 0|16@1- (0.01,0) [-327.68|327.67] "deg"')
    text = text.replace("CM_ SG_ 384 Angle", "CM_ SG_ 384 POS")
    path = tmp_path / "lab_exo.dbc"
    path.write_text(text)
    return path


def test_an_edited_profile_drives_another_layout(tmp_path: Path) -> None:
    edited = {
        "database": str(lab_database(tmp_path)),
        "joints": {"left_hip": 11, "left_knee": 12, "right_hip": 13, "right_knee": 14},
        "messages": {"joint_state": {"name": "JNT_FB", "id": 0x500},
                     "torque_command": {"name": "JNT_CMD", "id": 0x540},
                     "control": {"id": 0x020}, "device_heartbeat": {"id": 0x77F}},
        "signals": {"joint_state": {"angle": "POS"}},
    }
    ctx = can_context(**edited)
    monitor = can.Bus(interface="virtual", channel=ctx.options["channel"])
    driver = CanExoskeleton(ctx)
    try:
        result = driver.run_trial(command(1.0))
        assert result.completed, result.fault
        ids = set()
        while (msg := monitor.recv(0.0)) is not None:
            ids.add(msg.arbitration_id)
        assert {0x50B, 0x50C, 0x50D, 0x50E, 0x54B, 0x54E, 0x020, 0x77F} <= ids
        assert not ids & {0x181, 0x201, 0x010, 0x701}
        assert np.degrees(result.samples.angle[:, 0, 1]).max() > 40  # degrees converted
    finally:
        monitor.shutdown()
        driver.close()


# -- whole days over CAN, from the command line ----------------------------------------------
def journal_events(cli: CLI) -> list[dict[str, Any]]:
    return read_journal(cli.participant("S1", "quick") / "journal.jsonl").events


def load_generator() -> Any:
    """bench/load.py, the bounded load generator (.ci/run uses it too)."""
    spec = importlib.util.spec_from_file_location(
        "hilo_bench_load", Path(__file__).resolve().parents[1] / "bench" / "load.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def no_fault(cli: CLI) -> list[dict[str, Any]]:
    """The day's completed trials, after checking that nothing faulted or stopped."""
    events = journal_events(cli)
    assert [e for e in events if e["event"] in ("trial_aborted", "session_interrupted")] == []
    return [e for e in events if e["event"] == "trial_completed"]


@pytest.fixture(scope="module")
def saturated_day(tmp_path_factory: pytest.TempPathFactory) -> CLI:
    """A short day over CAN in lock-step while every core is saturated by a bounded load
    generator (started and stopped here); the tests below share it."""
    cli = CLI(tmp_path_factory.mktemp("saturated"))
    with load_generator().saturate(seconds=300):
        run = cli.run("+participant=S1", "device=exo_h3", *SHORT)
    assert run.returncode == 0, run.stderr[-2000:]
    return cli


@pytest.mark.slow
def test_a_day_runs_over_can_and_journals_the_loop(saturated_day: CLI) -> None:
    """Simulated time is not wall time: with every core busy, no fault in the journal."""
    trials = no_fault(saturated_day)
    assert len(trials) == 1 + 14 + 4 + 1
    for t in trials:
        d = t["diagnostics"]
        assert d["pacing"] == "lockstep" and d["ticks"] == t["n_samples"]
        assert d["missed_deadlines"] == 0 and d["torque_clamps"] == 0
        assert set(d["latency_ms"]) == {"p50", "p99", "max"}
        assert "firmware" in t["device_state"]
    json.dumps(trials)


def test_edited_ids_work_from_the_command_line(cli: CLI) -> None:
    run = cli.run("+participant=S1", "device=exo_h3", *SHORT,
                  "protocol.optimisation.bouts_per_day=1", "protocol.optimisation.trial_s=2",
                  "device.options.messages.joint_state.id=0x300",
                  "device.options.messages.torque_command.id=0x340",
                  "device.options.joints.left_hip=5", "device.options.joints.right_knee=9")
    assert run.returncode == 0, run.stderr[-2000:]


def test_a_bad_option_on_the_command_line_is_one_line_and_writes_nothing(cli: CLI) -> None:
    run = cli.run("+participant=S1", "device=exo_h3", *SHORT, "+device.options.bitrat=500000")
    assert run.returncode == 2
    assert "device.options.bitrat" in run.stderr and "Traceback" not in run.stderr
    assert not cli.participant("S1", "quick").exists()


@pytest.mark.slow
def test_a_silent_device_stops_the_session_safely_and_it_resumes(cli: CLI, saturated_day: CLI
                                                                  ) -> None:
    reference = saturated_day  # (the same day, uninterrupted, on a saturated machine)
    silent = "device.options.simulated_firmware.faults.silent_after_s=10"
    run = cli.run("+participant=S1", "device=exo_h3", *SHORT, silent)
    assert run.returncode == 3, run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    events = journal_events(cli)
    aborted = [e for e in events if e["event"] == "trial_aborted"]
    assert aborted and aborted[-1]["diagnostics"]["fault"]["kind"] == "joint_state_timeout"
    assert events[-1]["event"] == "session_interrupted"
    again = cli.run("+participant=S1", "device=exo_h3", *SHORT)
    assert again.returncode == 0, again.stderr[-2000:]
    done = [e["step"] for e in journal_events(cli) if e["event"] == "trial_completed"]
    assert len(done) == len(set(done)) == 20
    table = cli.participant("S1", "quick") / "trials.csv"  # lock-step is reproducible:
    assert table.read_bytes() == (reference.participant("S1", "quick") / "trials.csv"
                                  ).read_bytes()  # the resumed day equals an uninterrupted one


# -- lock-step does not care about the machine's speed --------------------------------------
#: The CLI with its host loop stalling for ``stall_s`` every 500 ticks (a Python -c).
STALLING_CLI = """
import sys, time
from hilo_protocol.drivers.can.loop import HostLoop
stall_s = float(sys.argv.pop(1))
original = HostLoop.process
def process(self, run, tick):
    if tick.index % 500 == 250:
        time.sleep(stall_s)
    original(self, run, tick)
HostLoop.process = process
from hilo_protocol.cli import main
main()
"""


def run_stalling(cli: CLI, stall_s: float, *args: str) -> Run:
    proc = subprocess.run([sys.executable, "-c", STALLING_CLI, str(stall_s), *args],
                          cwd=cli.cwd, env=cli.env(), capture_output=True, text=True,
                          timeout=600, check=False)
    return Run(proc.returncode, proc.stdout, proc.stderr)


@pytest.mark.slow
def test_a_lockstep_day_with_a_stalling_host_loop_is_the_same_day(cli: CLI,
                                                                  saturated_day: CLI) -> None:
    """Simulated time is not wall time: with the host loop stalling longer than every
    watchdog time, the day completes without a fault, and its trials are those of the
    day on a saturated machine, to the byte."""
    stall_s = 0.25  # > loop_timeout_s, state_timeout_s and the device's command timeout
    run = run_stalling(cli, stall_s, "+participant=S1", "device=exo_h3", *SHORT)
    assert run.returncode == 0, run.stderr[-2000:]
    assert len(no_fault(cli)) == 20
    assert (cli.participant("S1", "quick") / "trials.csv").read_bytes() == (
        saturated_day.participant("S1", "quick") / "trials.csv").read_bytes()


@pytest.mark.alone
@pytest.mark.slow
def test_the_quick_protocol_runs_over_can_as_shipped_on_a_saturated_machine(cli: CLI) -> None:
    with load_generator().saturate(seconds=900):
        run = cli.run("+participant=S1", "device=exo_h3", "protocol=quick", timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    assert not [e for e in journal_events(cli) if e["event"] in (
        "trial_aborted", "session_interrupted")]


@pytest.mark.alone
@pytest.mark.slow
def test_a_short_day_over_can_in_real_time(cli: CLI) -> None:
    run = cli.run("+participant=S1", "device=exo_h3", *SHORT, "realtime=true",
                  "protocol.optimisation.break_s=1", "protocol.familiarisation.break_after_s=1",
                  timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    trials = [e for e in journal_events(cli) if e["event"] == "trial_completed"]
    assert all(t["diagnostics"]["pacing"] == "realtime" for t in trials)


@pytest.mark.parametrize("realtime", [False, True])
def test_the_loop_runs_at_1_khz(realtime: bool) -> None:
    """Every period of the trial accounted for; how late they were (missed deadlines,
    jitter) is bench/bench_can_loop.py's figure, not a pass/fail threshold."""
    driver = CanExoskeleton(can_context(realtime=realtime, patient=realtime, rate_hz=1000.0))
    try:
        result = driver.run_trial(command(1.0))
        d = result.diagnostics
        assert result.completed, result.fault
        assert d["ticks"] + d["lost_ticks"] == 1000 and len(result.samples) == d["ticks"]
        if not realtime:
            assert d["lost_ticks"] == d["incomplete_ticks"] == d["missed_deadlines"] == 0
    finally:
        driver.close()
