"""The Technaid Exo-H3 profile (devices/technaid_h3.yaml, docs/can.md §11).

The frames on the virtual bus are decoded here BY HAND from the H3's published ids and
scaling (Technaid's public ROS hardware interface: commands are six signed or unsigned
bytes, right hip, knee, ankle, left hip, knee, ankle; high-resolution status frames three
little-endian int16 per leg in tenths) — neither through the driver's layout nor through
the shipped DBC, so a wrong id or scale in either shows up here.
"""

from __future__ import annotations

import csv
import itertools
import json
import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import can
import cantools
import numpy as np
import pytest
from omegaconf import OmegaConf

from hilo_protocol.clock import SimulatedClock, WallClock
from hilo_protocol.config.schema import DeviceLimitsConfig
from hilo_protocol.core_types import SampleBlock
from hilo_protocol.device_context import DeviceContext, DeviceLimits
from hilo_protocol.drivers.base import DeviceDriver
from hilo_protocol.drivers.can import CanExoskeleton
from hilo_protocol.drivers.can.h3_firmware import TechnaidH3Firmware
from hilo_protocol.drivers.can.options import FirmwareFaults, parse_options
from hilo_protocol.drivers.safety import Fault, FaultKind
from hilo_protocol.errors import UserError
from hilo_protocol.resources import devices_dir
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import read_journal
from hilo_protocol.testing.driver import CommandMonitor, DriverConformance, WireCommand
from tests.can_helpers import CONTROLLER, PATH, command, merge
from tests.can_helpers import limits as generic_limits
from tests.can_helpers import profile as generic_profile
from tests.conftest import CLI

#: The H3's published frame ids (h3_definition.h's CommandCANFrame / StatusCANFrame).
TO_H3 = {"JointControl": 70, "ControlType": 71, "PositionSetpoint": 72, "TorqueSetpoint": 73,
         "StiffnessSetpoint": 74, "MinAnglesAccepted": 75, "PercentageOfAssistance": 76,
         "MaxAnglesAccepted": 80, "ExoCommand": 81, "Configuration": 82,
         "RightLegDutyCycle": 83, "LeftLegDutyCycle": 84, "CommunicationMode": 85}
FROM_H3 = {"ConfigurationResponse": 100, "JointAngle": 110, "JointTorque": 120,
           "JointFootSwitch": 130, "JointMotorTorque": 140, "ExoStateFrame": 150,
           "RightLegAngle": 50, "LeftLegAngle": 51, "RightLegVelocity": 52,
           "LeftLegVelocity": 53, "RightLegTorque": 54, "LeftLegTorque": 55,
           "RightLegMotorTorque": 56, "LeftLegMotorTorque": 57, "JointFootSwitch2": 58,
           "ExoStateFrame2": 59}
CONTROL_TYPE, TORQUE_SETPOINT, MIN_ANGLES, MAX_ANGLES, COMM_MODE = 71, 73, 75, 80, 85
#: The driver's joints (left hip, left knee, right hip, right knee) in the H3's byte order.
H3_BYTE = (3, 4, 0, 1)
SIM_SYNC = 0x7E0
_channels = itertools.count()


def h3_profile() -> dict[str, Any]:
    """devices/technaid_h3.yaml as plain containers."""
    return OmegaConf.to_container(OmegaConf.load(devices_dir() / "technaid_h3.yaml"))  # type: ignore[return-value]


def h3_context(realtime: bool = False, patient: bool = False,
               limit_overrides: dict[str, Any] | None = None, **options: Any) -> DeviceContext:
    """A context for the H3 profile on a fresh virtual channel."""
    prof = h3_profile()
    lims = {**prof["limits"], **(limit_overrides or {})}
    if patient:  # real time on a busy machine: a test of what happens, not how fast
        lims = {**lims, "state_timeout_s": 2.0, "loop_timeout_s": 0.5}
        options = merge({"simulated_firmware": {"command_timeout_s": 1.0,
                                                "host_heartbeat_timeout_s": 3.0}}, options)
    opts = merge(prof["options"], {"channel": f"h3-test-{os.getpid()}-{next(_channels)}",
                                   **options})
    return DeviceContext(
        participant_id="S1", participant_seed=1, trained_leg="left", reference_path=PATH,
        controller=CONTROLLER, limits=DeviceLimits.from_config(DeviceLimitsConfig(**lims)),
        rate_hz=100.0, clock=WallClock() if realtime else SimulatedClock(),
        realtime=realtime, options=opts)


# -- the wire, decoded by hand ---------------------------------------------------------------
@dataclass(frozen=True)
class Frame:
    """One frame the host sent to the H3, decoded from the published layout."""

    index: int
    frame_id: int
    values: tuple[int, ...]  # the six joints' bytes, H3 order (signed where published so)

    @property
    def joints(self) -> tuple[int, ...]:
        """The driver's four joints (left hip, left knee, right hip, right knee)."""
        return tuple(self.values[b] for b in H3_BYTE)

    @property
    def is_safe(self) -> bool:
        """Zero torque on every joint, or every motor disabled."""
        if self.frame_id in (TORQUE_SETPOINT, CONTROL_TYPE):
            return all(v == 0 for v in self.values)
        return self.frame_id not in (SIM_SYNC,)

    @property
    def is_live(self) -> bool:
        """A frame that lets the device apply torque."""
        return (self.frame_id in (TORQUE_SETPOINT, CONTROL_TYPE, SIM_SYNC)
                and not self.is_safe)


def decode(msg: can.Message, index: int) -> Frame | None:
    """A host frame by the published layout (None: not a command to the H3)."""
    fid, data = msg.arbitration_id, bytes(msg.data)
    if msg.is_extended_id or fid not in (*TO_H3.values(), SIM_SYNC):
        return None
    if fid == SIM_SYNC:
        return Frame(index, fid, ())
    assert len(data) >= 6, (fid, data)
    signed = fid not in (CONTROL_TYPE, COMM_MODE, 76, 81)
    values = struct.unpack("<6b" if signed else "<6B", data[:6])
    return Frame(index, fid, values)


def leg_status(msg: can.Message) -> tuple[float, float, float]:
    """A high-resolution status frame: three little-endian int16 in tenths."""
    return tuple(v / 10.0 for v in struct.unpack("<3h", bytes(msg.data)[:6]))  # type: ignore[return-value]


class H3Wire:
    """A second node on the channel: every host frame, by hand; status frames kept too."""

    def __init__(self, channel: str, interface: str = "virtual") -> None:
        self.bus = can.Bus(interface=interface, channel=channel)
        self.frames: list[Frame] = []
        self.status: list[can.Message] = []

    def poll(self) -> list[Frame]:
        """Every host frame so far, in order."""
        while (msg := self.bus.recv(0.0)) is not None:
            frame = decode(msg, len(self.frames))
            if frame is not None:
                self.frames.append(frame)
            elif msg.arbitration_id in FROM_H3.values():
                self.status.append(msg)
        return list(self.frames)

    def commands(self) -> list[WireCommand]:
        """The conformance suite's view: torque per joint, enable, step."""
        out = []
        for f in self.poll():
            if f.frame_id == TORQUE_SETPOINT:
                out += [WireCommand("torque", j, float(t), enable=t != 0)
                        for j, t in enumerate(f.joints)]
            elif f.frame_id == CONTROL_TYPE:
                out.append(WireCommand("enable", enable=any(v == 3 for v in f.joints)))
            elif f.frame_id == SIM_SYNC:
                out.append(WireCommand("step"))
        return out

    def close(self) -> None:
        """Leave the channel."""
        self.bus.shutdown()


@pytest.fixture
def h3() -> Iterator[tuple[CanExoskeleton, H3Wire]]:
    ctx = h3_context(block_s=0.25)
    wire = H3Wire(ctx.options["channel"])  # before the driver: its start-up frames too
    driver = CanExoskeleton(ctx)
    driver.start_day(1, None)
    yield driver, wire
    driver.close()
    wire.close()


# -- the profile and its DBC -------------------------------------------------------------------
def test_the_dbc_carries_the_published_ids_and_the_profile_loads() -> None:
    db = cantools.database.load_file(str(devices_dir() / "technaid_h3.dbc"))
    ids = {m.name: m.frame_id for m in db.messages}
    assert {k: ids[k] for k in TO_H3} == TO_H3 and {k: ids[k] for k in FROM_H3} == FROM_H3
    assert all(not m.is_extended_frame for m in db.messages)
    prof = h3_profile()
    options = parse_options(prof["options"], prof["rate_hz"])
    assert options.packed is not None and options.bitrate == 1_000_000
    assert options.simulated_firmware.personality == "technaid_h3"


@pytest.mark.parametrize(("extra", "key"), [
    ({"joints": {"left_hip": 1}}, "device.options.joints"),
    ({"messages": {"joint_state": {"name": "JointState", "id": 0x180}}},
     "device.options.messages.joint_state"),
    ({"packed": {"torque_command": [{"name": "TorqueSetpoint", "id": 73,
                                     "signals": {"left_hip.torque": "LeftHip"}}]}},
     "device.options.packed.torque_command"),
    ({"packed": {"enable": [{"name": "ControlType", "signals": {"RightHip": "lots"}}]}},
     r"device.options.packed.enable[0].signals.RightHip"),
    ({"packed": {"joint_state": [{"name": "RightLegAngle",
                                  "signals": {"right_elbow.angle": "Hip"}}]}},
     r"device.options.packed.joint_state[0].signals.right_elbow.angle"),
    ({"simulated_firmware": {"personality": "exo_h4"}},
     "device.options.simulated_firmware.personality"),
])
def test_a_bad_packed_option_names_its_key(extra: dict[str, Any], key: str) -> None:
    opts = h3_profile()["options"]
    if "packed" in extra:
        opts["packed"] = {**opts["packed"], **extra.pop("packed")}
    opts = merge(opts, extra)
    with pytest.raises(UserError, match=key.replace(".", r"\.").replace("[", r"\[").replace(
            "]", r"\]")):
        parse_options(opts, 100.0)


def test_the_h3_personality_on_a_database_without_the_h3s_frames_is_one_line() -> None:
    opts = merge(generic_profile()["options"], {"simulated_firmware": {
        "personality": "technaid_h3"}})
    with pytest.raises(UserError, match=r"simulated_firmware\.personality.*technaid_h3\.dbc"):
        CanExoskeleton.check_profile(opts, generic_limits(), realtime=False)


def test_a_limit_that_does_not_fit_the_h3s_bytes_is_one_line() -> None:
    with pytest.raises(UserError, match=r"device\.limits"):
        CanExoskeleton.check_profile(h3_profile()["options"], DeviceLimits.from_config(
            DeviceLimitsConfig(**{**h3_profile()["limits"], "hip_angle_deg": [-25, 130]})),
            realtime=False)


# -- what goes on the wire ---------------------------------------------------------------------
def test_start_up_sets_the_envelopes_angles_and_the_high_resolution_mode(h3: tuple[
        CanExoskeleton, H3Wire]) -> None:
    driver, wire = h3
    assert driver.run_trial(command(1.0)).completed
    frames = wire.poll()
    first = {f.frame_id: f for f in reversed(frames)}  # each id's first frame
    order = [f.frame_id for f in frames]
    assert order.index(MIN_ANGLES) < order.index(MAX_ANGLES) < order.index(COMM_MODE) < (
        order.index(CONTROL_TYPE))
    # hips [-25, 100], knees [-20, 100] (the envelope), ankles the H3's defaults
    assert first[MIN_ANGLES].values == (-25, -20, -25, -25, -20, -25)
    assert first[MAX_ANGLES].values == (100, 100, 25, 100, 100, 25)
    assert first[COMM_MODE].values[0] == 3  # high resolution
    # the trial: torque control on both hips and knees, ankles motor disabled
    assert first[CONTROL_TYPE].values == (3, 3, 0, 3, 3, 0)
    assert isinstance(driver.firmware, TechnaidH3Firmware)
    assert driver.firmware.min_deg.tolist() == [-25, -20, -25, -25, -20, -25]


def test_every_command_is_within_the_limits_and_the_status_is_decoded_as_published(
        h3: tuple[CanExoskeleton, H3Wire]) -> None:
    driver, wire = h3
    result = driver.run_trial(command(2.0, k=400.0))
    assert result.completed
    torques = [f for f in wire.poll() if f.frame_id == TORQUE_SETPOINT]
    assert len(torques) >= len(result.samples)  # one frame per sample (and the safe state)
    limit = driver.context.limits.max_torque
    assert all(abs(v) <= limit for f in torques for v in f.values)
    assert all(f.values[2] == 0 and f.values[5] == 0 for f in torques)  # ankles: none
    live = [f for f in torques if any(f.values)]
    assert live and max(abs(v) for f in live for v in f.values) > 5
    # each live frame is the sample's command rounded to whole Nm (the H3's resolution)
    commanded = np.rint(result.samples.torque.reshape(-1, 4))
    sent = np.array([f.joints for f in torques[:len(commanded)]], dtype=float)
    assert np.array_equal(sent, commanded)
    # the host's angles are the status frames' tenths of a degree (right leg: frame 50)
    right = [leg_status(m) for m in wire.status if m.arbitration_id == 50]
    assert right
    hip_knee = np.round(np.degrees(result.samples.angle[:, 1, :]), 1)  # right hip, knee
    on_wire = {(round(h, 1), round(k, 1)) for h, k, _ in right}
    assert all((float(h), float(k)) in on_wire for h, k in hip_knee)


def safe_tail(wire: H3Wire, mark: int) -> list[Frame]:
    """The host's frames from the first zero-torque frame after ``mark`` on."""
    after = wire.poll()[mark:]
    first = next(i for i, f in enumerate(after) if f.frame_id == TORQUE_SETPOINT and f.is_safe)
    return after[first:]


FAULTS = ["operator_stop", "loop_stall", "device_button", "angle_limit", "device_silent"]


@pytest.mark.parametrize("fault", FAULTS)
def test_every_fault_ends_in_the_h3s_safe_state_and_nothing_live_until_re_arm(
        fault: str) -> None:
    """Zero torque on every joint (73), then every motor disabled (71), at once; then
    nothing that lets the H3 apply torque until the explicit re-arm."""
    overrides = {"knee_angle_deg": [-20.0, 20.0]} if fault == "angle_limit" else None
    ctx = h3_context(block_s=0.1, limit_overrides=overrides)
    wire = H3Wire(ctx.options["channel"])
    driver = CanExoskeleton(ctx)
    faults: list[Fault] = []
    driver.add_fault_listener(faults.append)
    try:
        driver.start_day(1, None)
        firmware = driver.firmware
        assert isinstance(firmware, TechnaidH3Firmware)
        marks: list[int] = []

        def on_block(_block: SampleBlock) -> None:
            if marks:
                return
            marks.append(len(wire.poll()))
            if fault == "operator_stop":
                driver.emergency_stop("stop")
            elif fault == "loop_stall":
                assert driver.watchdog is not None
                driver.watchdog.check(now=driver.watchdog.now() + 60.0)
            elif fault == "device_button":
                firmware.press_estop()
            elif fault == "device_silent":
                firmware.set_faults(FirmwareFaults(silent_after_s=0.0))

        if fault == "angle_limit":
            marks.append(len(wire.poll()))
        result = driver.run_trial(command(20.0), on_block)
        assert not result.completed and faults and driver.faulted
        expected = {"operator_stop": FaultKind.emergency_stop,
                    "loop_stall": FaultKind.loop_stalled,
                    "device_button": FaultKind.device_fault,
                    "angle_limit": FaultKind.angle_limit,
                    "device_silent": FaultKind.joint_state_timeout}[fault]
        assert faults[0].kind == expected, faults[0]
        driver.safe_state()  # what the engine does next must not bring torque back
        assert not driver.run_trial(command(1.0)).completed
        time.sleep(0.1)
        tail = safe_tail(wire, marks[0])
        assert tail[0].frame_id == TORQUE_SETPOINT and tail[1].frame_id == CONTROL_TYPE
        assert tail[1].values == (0,) * 6  # motor disabled, all six joints
        assert not [f for f in tail if f.is_live], [f for f in tail if f.is_live][:3]
        if fault != "device_silent":  # (a silent device: its state is its own)
            assert firmware.command.tolist() == [0.0] * 4 and not firmware.enabled
            assert firmware.control_type.tolist() == [0] * 6
        if fault == "device_button":
            firmware.release_estop()
        if fault == "device_silent":
            firmware.set_faults(FirmwareFaults())
        if fault == "angle_limit":
            return  # (the participant's knee is still beyond 20°: it would trip again)
        seen = len(wire.poll())
        driver.arm()
        again = driver.run_trial(command(1.0))
        assert again.completed, again.fault
        after = wire.poll()[seen:]
        assert [f for f in after if f.frame_id == TORQUE_SETPOINT and not f.is_safe]
    finally:
        driver.close()
        wire.close()


# -- the conformance suite -----------------------------------------------------------------------
class H3Conformance(DriverConformance):
    """The CAN driver on the H3 profile, its wire decoded by hand."""

    streaming = True

    def command_monitor(self, driver: DeviceDriver) -> CommandMonitor | None:
        assert isinstance(driver, CanExoskeleton)
        try:
            return H3Wire(driver.options.channel, driver.options.interface)
        except (can.CanError, OSError, ValueError) as exc:  # no second handle on this one
            pytest.skip(f"cannot watch {driver.options.interface} {driver.options.channel}: "
                        f"{exc}")


class TestTechnaidH3Lockstep(H3Conformance):
    """Lock-step with the simulated H3."""

    def make_driver(self) -> DeviceDriver:
        return CanExoskeleton(h3_context(block_s=0.25))


class TestTechnaidH3Realtime(H3Conformance):
    """Real time with the simulated H3 streaming at 100 Hz (patient timeouts)."""

    trial_s = 0.5

    def make_driver(self) -> DeviceDriver:
        return CanExoskeleton(h3_context(realtime=True, patient=True, block_s=0.1))


@pytest.mark.hardware
class TestTechnaidH3Hardware(H3Conformance):
    """The real H3, on the bench and unloaded (docs/can.md §11's checklist first):
    HILO_H3_INTERFACE (pcan, socketcan), HILO_H3_CHANNEL (PCAN_USBBUS1, can0)."""

    trial_s = 2.0
    stop_within_s = 0.3

    def make_driver(self) -> DeviceDriver:
        interface = os.environ.get("HILO_H3_INTERFACE")
        if not interface:
            pytest.skip("set HILO_H3_INTERFACE and HILO_H3_CHANNEL to run on the H3")
        return CanExoskeleton(h3_context(
            realtime=True, interface=interface,
            channel=os.environ.get("HILO_H3_CHANNEL", "PCAN_USBBUS1"),
            limit_overrides={"max_torque_nm": 5.0}, simulated_firmware={"enabled": False}))


# -- whole days through the command line ------------------------------------------------------
def journal(cli: CLI) -> list[dict[str, Any]]:
    return read_journal(cli.participant("S1", "quick") / "journal.jsonl").events


def trials(cli: CLI) -> list[dict[str, str]]:
    with (cli.participant("S1", "quick") / "trials.csv").open() as f:
        return list(csv.DictReader(f))


#: The quick protocol with trials of a few seconds (as tests/test_can.py's days).
SHORT = ["protocol=quick", "protocol.familiarisation.duration_s=4",
         "protocol.optimisation.trial_s=3", "protocol.optimisation.discard_s=1",
         "protocol.validation.trial_s=3", "protocol.validation.discard_s=1",
         "protocol.final.trial_s=3", "protocol.final.discard_s=1"]


@pytest.fixture(scope="module")
def h3_day(tmp_path_factory: pytest.TempPathFactory) -> CLI:
    """A day of the quick protocol (short trials) over the H3 profile, lock-step, through
    the real CLI."""
    cli = CLI(tmp_path_factory.mktemp("h3-day"))
    run = cli.run("+participant=S1", "device=technaid_h3", *SHORT, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    return cli


def check_day(cli: CLI) -> None:
    """Twenty trials completed in lock-step, each sample answered, nothing aborted."""
    events = journal(cli)
    assert not [e for e in events if e["event"] in (EventName.trial_aborted,
                                                     EventName.session_interrupted)]
    done = [e for e in events if e["event"] == EventName.trial_completed]
    assert len(done) == 20
    for t in done:
        d = t["diagnostics"]
        assert d["pacing"] == "lockstep" and d["ticks"] == t["n_samples"]
        assert d["torque_clamps"] == 0 and d["incomplete_ticks"] == 0
    json.dumps(done)


@pytest.mark.slow
def test_a_day_of_the_quick_protocol_runs_over_the_h3_profile(h3_day: CLI) -> None:
    check_day(h3_day)


@pytest.mark.slow
def test_the_quick_protocol_as_shipped_runs_over_the_h3_profile(cli: CLI) -> None:
    run = cli.run("+participant=S1", "device=technaid_h3", "protocol=quick", timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    check_day(cli)


@pytest.mark.slow
def test_technaid_h3_and_exo_h3_give_the_same_day_but_for_the_wire(h3_day: CLI,
                                                                      tmp_path: Any) -> None:
    """device=exo_h3 with nothing else changed: the same steps, samples and stiffnesses
    asked for; the costs differ only by the H3's whole-Nm torque and 0.1° angles."""
    cli = CLI(tmp_path)
    run = cli.run("+participant=S1", "device=exo_h3", *SHORT, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    h3_rows, exo_rows = trials(h3_day), trials(cli)
    assert [r["step"] for r in h3_rows] == [r["step"] for r in exo_rows]
    h3_done = [e for e in journal(h3_day) if e["event"] == EventName.trial_completed]
    exo_done = [e for e in journal(cli) if e["event"] == EventName.trial_completed]
    assert [e["n_samples"] for e in h3_done] == [e["n_samples"] for e in exo_done]
    # the first generation is drawn before any cost is known: the same candidates
    first = [i for i, r in enumerate(h3_rows) if r["generation"] == "1"]
    assert first and all((h3_rows[i]["k_hip"], h3_rows[i]["k_knee"]) == (
        exo_rows[i]["k_hip"], exo_rows[i]["k_knee"]) for i in first)
    h3_cost = np.array([float(r["cost"]) for r in h3_rows])
    exo_cost = np.array([float(r["cost"]) for r in exo_rows])
    assert np.all(np.isfinite(h3_cost)) and np.all(np.isfinite(exo_cost))
    unassisted = [i for i, r in enumerate(h3_rows) if "no_assistance" in r["step"]]
    assert unassisted and np.allclose(h3_cost[unassisted], exo_cost[unassisted], rtol=0.02)
    assert np.allclose(h3_cost[first], exo_cost[first], rtol=0.15)  # whole-Nm torque


@pytest.mark.slow
def test_a_silent_h3_stops_the_session_safely_and_the_day_resumes(cli: CLI) -> None:
    silent = "device.options.simulated_firmware.faults.silent_after_s=10"
    run = cli.run("+participant=S1", "device=technaid_h3", *SHORT, silent)
    assert run.returncode == 3, run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    aborted = [e for e in journal(cli) if e["event"] == EventName.trial_aborted]
    assert aborted and aborted[-1]["diagnostics"]["fault"]["kind"] == "joint_state_timeout"
    again = cli.run("+participant=S1", "device=technaid_h3", *SHORT)
    assert again.returncode == 0, again.stderr[-2000:]
    done = [e["step"] for e in journal(cli) if e["event"] == EventName.trial_completed]
    assert len(done) == len(set(done)) == 20
