"""One model, one tracker, one controller: the simulator and the CAN device agree.

* the compiled loop's inlined tracker and controller give the bits of the shared
  functions (:mod:`hilo_protocol.path_tracker`, :mod:`hilo_protocol.controller`, the
  safety envelope's ramp) on the same poses;
* the open-loop plant API, fed the closed loop's torques, walks the closed loop's poses;
* ``device=sim`` and ``device=exo_h3`` (simulated firmware, lock-step) give the same trial
  costs; in the bus's steps (as ``devices/sim.yaml`` ships it) the simulator gives the CAN
  device's samples bit for bit, and the same first generation of a quick day from the
  command line;
* the default error-rate filter keeps the loop stable at ``K = 400`` for the lightest limbs.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hilo_protocol.controller import ControllerSettings, ControllerState
from hilo_protocol.core_types import TrialCommand
from hilo_protocol.cost import CostWeights, kept_samples, trial_cost
from hilo_protocol.device_context import DeviceLimits
from hilo_protocol.drivers.base import DeviceDriver
from hilo_protocol.drivers.can import CanExoskeleton
from hilo_protocol.drivers.can.firmware import SimulatedFirmware
from hilo_protocol.drivers.can.loop import HostLoop, TrialRun
from hilo_protocol.drivers.safety import SafetyEnvelope
from hilo_protocol.drivers.sim import STATE_VERSION, SimulatedExoskeleton
from hilo_protocol.errors import UserError
from hilo_protocol.reference_path import NORMATIVE_FOURIER, path_from_fourier
from hilo_protocol.resources import devices_dir
from hilo_protocol.sim import PathTables, SimState, TrialSimulation, draw_participant
from tests.can_helpers import DBC, can_context
from tests.conftest import CLI

PATH = path_from_fourier(NORMATIVE_FOURIER, 1000)
TABLES = PathTables.cached(PATH)
CONTROLLER = ControllerSettings(dead_band_rad=math.radians(1.0), critical_damping=10.0,
                                torque_limit=40.0)


def closed_loop(stiffness: np.ndarray, *, seed: int = 1, ramp_s: float = 1.0,
                limit: float = 40.0, controller: ControllerSettings = CONTROLLER,
                duration_s: float = 10.0, jit: bool = True) -> TrialSimulation:
    sim = TrialSimulation(draw_participant(seed), TABLES, controller, limit, 100.0, 0,
                          stiffness, True, duration_s, 5, SimState(), ramp_s=ramp_s, jit=jit)
    sim.run()
    return sim


@pytest.mark.parametrize("case", [
    {"stiffness": [[200.0, 300.0], [50.0, 50.0]]},
    {"stiffness": [[400.0, 400.0], [400.0, 0.0]], "limit": 6.0},  # saturating
    {"stiffness": [[120.0, 0.0], [0.0, 260.0]], "ramp_s": 0.0, "seed": 4},
    {"stiffness": [[350.0, 150.0], [80.0, 80.0]], "seed": 3,
     "controller": dataclasses.replace(CONTROLLER, error_rate_cutoff_hz=0.0)},  # unfiltered
])
def test_the_kernels_tracker_and_controller_are_the_shared_functions(case: dict) -> None:
    kwargs = {k: v for k, v in case.items() if k != "stiffness"}
    k = np.array(case["stiffness"])
    sim = closed_loop(k, **kwargs)
    samples = sim._block(0, sim.n)
    # the same poses through the shared tracker, controller and the envelope's ramp
    reference = PATH.closest_point(samples.angle)
    np.testing.assert_array_equal(samples.reference, reference)
    limits = DeviceLimits(max_stiffness=400.0, max_torque=kwargs.get("limit", 40.0),
                          ramp_s=kwargs.get("ramp_s", 1.0))
    envelope = SafetyEnvelope(limits, lambda fault: None)
    envelope.begin_trial()
    controller = ControllerState(kwargs.get("controller", CONTROLLER), 100.0, k,
                                 torque_limit=kwargs.get("limit", 40.0))
    for n in range(sim.n):
        torque, error = controller.step(samples.angle[n], reference[n])
        np.testing.assert_array_equal(samples.tracking_error[n], error)
        np.testing.assert_array_equal(samples.torque[n], envelope.limit_torque(torque, 0.01))
    assert np.abs(samples.torque).max() > 0.0
    if "limit" in kwargs:
        assert np.mean(np.abs(samples.torque) == kwargs["limit"]) > 0.05


def test_the_closed_loop_is_the_open_loop_plant_fed_its_torques() -> None:
    k = np.array([[300.0, 250.0], [50.0, 50.0]])
    closed = closed_loop(k)
    samples = closed._block(0, closed.n)
    open_ = TrialSimulation(draw_participant(1), TABLES, None, 40.0, 100.0, 0, k, True,
                            10.0, 5, SimState())
    np.testing.assert_array_equal(open_.pose, samples.angle[0])
    angles = [open_.pose]
    for n in range(closed.n):
        angles.append(open_.step(samples.torque[n]))
    np.testing.assert_array_equal(np.array(angles[:-1]), samples.angle)
    assert open_.finish().to_dict() == closed.final_state.to_dict()  # type: ignore[union-attr]
    # a block at once is the same as sample by sample, also in pure Python
    block = TrialSimulation(draw_participant(1), TABLES, None, 40.0, 100.0, 0, k, True,
                            10.0, 5, SimState(), jit=False)
    np.testing.assert_array_equal(block.apply(samples.torque).angle, samples.angle)
    # past the planned walk the participant stands still
    np.testing.assert_array_equal(open_.step(np.full((2, 2), 40.0)), angles[-1])


@pytest.mark.parametrize("human", [
    {"stiffness": (60.0, 60.0), "swing_factor": (0.5, 0.3), "damping": (2.0, 0.5)},  # weakest
    {"stiffness": (150.0, 110.0), "swing_factor": (0.8, 0.6), "damping": (6.0, 2.0)},  # stiffest
])
def test_the_default_filter_keeps_the_lightest_limbs_stable_at_400(human: dict) -> None:
    """The lightest limbs of the population at K = 400, in the linear regime: no dead band,
    no torque limit, a participant walking exactly on the path, started 1e-4 rad off it.
    With the default low-pass the torque stays small; with a raw backward difference, or a
    cutoff well above the default, the sampled loop is unstable (torques of 10³ Nm)."""
    p = dataclasses.replace(draw_participant(1), inertia=(0.9, 0.25), mismatch_deg=0.0,
                            stride_sd_deg=0.0, **human)
    k = np.full((2, 2), 400.0)

    def peak_torque(cutoff_hz: float) -> float:
        controller = ControllerSettings(0.0, 10.0, 1e9, cutoff_hz)
        sim = TrialSimulation(p, TABLES, controller, 1e9, 100.0, 0, k, True, 3.0, 5,
                              SimState())
        sim.leg_state[:, 0] -= 1e-4
        sim.leg_state[:, 1] += 1e-4
        return float(np.abs(sim.run().torque[100:]).max())

    assert peak_torque(CONTROLLER.error_rate_cutoff_hz) < 20.0
    assert peak_torque(0.0) > 500.0
    assert peak_torque(16.0) > 500.0


# -- the simulator and the CAN device --------------------------------------------------------
WEIGHTS = CostWeights()


def _cost(driver: DeviceDriver, k: np.ndarray, duration_s: float, seed: int) -> float:
    driver.start_day(1, None)
    return _trial_cost(driver, k, duration_s, seed)


def _trial_cost(driver: DeviceDriver, k: np.ndarray, duration_s: float, seed: int) -> float:
    """The cost of one trial on ``driver`` as the day stands (no new day first)."""
    result = driver.run_trial(TrialCommand("t", duration_s, k, True, seed))
    assert result.completed, result.fault
    s = result.samples
    keep = kept_samples(s.time_s, 1.0)
    return trial_cost(s.torque[keep][:, 0, :], s.tracking_error[keep][:, 0, :], k.ravel(),
                      WEIGHTS).total


#: Wall-clock watchdogs widened: on a loaded machine a 0.1 s stall is not what is tested.
PATIENT_LIMITS = {"state_timeout_s": 5.0, "loop_timeout_s": 5.0}
PATIENT_OPTIONS = {"heartbeat_timeout_s": 5.0,
                   "simulated_firmware": {"host_heartbeat_timeout_s": 5.0}}
PATIENT_CLI = [f"device.limits.{k}={v}" for k, v in PATIENT_LIMITS.items()]


def wire_resolution() -> dict[str, float]:
    """The ``exo_h3`` profile's steps (its DBC's scales), as the sim driver's options."""
    angle = DBC.get_message_by_name("JointState").get_signal_by_name("Angle")
    torque = DBC.get_message_by_name("TorqueCommand").get_signal_by_name("Torque")
    assert (angle.unit, torque.unit) == ("rad", "Nm")
    return {"angle_resolution_rad": float(angle.scale),
            "torque_resolution_nm": float(torque.scale)}


WIRE = wire_resolution()


def shipped_sim_options() -> dict[str, float]:
    """The shipped simulator profile's options (``devices/sim.yaml``)."""
    import yaml

    profile = yaml.safe_load((devices_dir() / "sim.yaml").read_text())
    return dict(profile["options"])


def test_the_shipped_simulator_measures_and_applies_in_the_buss_steps() -> None:
    """``device=sim`` as shipped is ``device=exo_h3`` in lock-step: its steps are the
    exo_h3 DBC's scales."""
    options = shipped_sim_options()
    assert {k: options[k] for k in WIRE} == WIRE


def _agreement(points: list[tuple[float, float]], duration_s: float,
               sim_options: dict[str, float]) -> list[float]:
    context = can_context(seed=1, limit_overrides=PATIENT_LIMITS, **PATIENT_OPTIONS)
    can = CanExoskeleton(context)
    sim = SimulatedExoskeleton(dataclasses.replace(context, options=sim_options))
    try:
        out = []
        for i, (hip, knee) in enumerate(points):
            k = np.array([[hip, knee], [50.0, 50.0]])
            a, b = _cost(can, k, duration_s, 100 + i), _cost(sim, k, duration_s, 100 + i)
            out.append(abs(a - b) / b)
        return out
    finally:
        can.close()
        sim.close()


def _two_trials_in_a_row() -> tuple[list[float], list[float]]:
    """Two 2-s trials of one day, the state carried from the first to the second: their
    costs on the CAN device in lock-step and on the shipped simulator."""
    context = can_context(seed=1, limit_overrides=PATIENT_LIMITS, **PATIENT_OPTIONS)
    can = CanExoskeleton(context)
    sim = SimulatedExoskeleton(dataclasses.replace(context, options=shipped_sim_options()))
    try:
        costs = []
        for driver in (can, sim):
            driver.start_day(1, None)
            costs.append([_trial_cost(driver, np.array([[k, k], [50.0, 50.0]]), 2.0, 7 + i)
                          for i, k in enumerate((100.0, 300.0))])
    finally:
        can.close()
        sim.close()
    return costs[0], costs[1]


def test_a_device_slow_to_settle_hands_the_next_walk_the_state_the_last_ended_in(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A device starved of CPU processes the host's disable 1.5 s late: the next walk
    still starts from the participant's state at the end of the last (the simulator's two
    trials cost the same to the bit). A wait that gave up after 1 s built the next walk
    from the state before the last one (CI, a cost 0.5 % off)."""
    original = SimulatedFirmware._disable

    def starved(self: SimulatedFirmware) -> None:
        if self.enabled:
            time.sleep(1.5)
        original(self)

    monkeypatch.setattr(SimulatedFirmware, "_disable", starved)
    can, sim = _two_trials_in_a_row()
    assert can == sim


def test_a_host_loop_slow_to_read_the_trials_end_gives_the_next_trial_its_own_first_sample(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The host loop, starved of CPU, reads the device's answer to a trial's last Sync
    only 1 s after the trial has ended: it is still that trial's, and the next trial
    starts at the next walk's first pose (the simulator's two trials to the bit). Read
    during the next trial, it was taken for that trial's first sample (CI, saturated)."""
    original = HostLoop.process

    def starved(self: HostLoop, run: TrialRun, tick: Any) -> None:
        original(self, run, tick)
        if tick.index >= run.n - 1:
            time.sleep(1.0)

    monkeypatch.setattr(HostLoop, "process", starved)
    can, sim = _two_trials_in_a_row()
    assert can == sim


def test_sim_and_can_give_the_same_trial_costs() -> None:
    """The few corners of the box, the shipped simulator and an exact one; the slow test
    below covers 21 points."""
    points = [(0.0, 0.0), (400.0, 400.0), (200.0, 100.0)]
    assert max(_agreement(points, 3.0, shipped_sim_options())) == 0.0
    exact = _agreement(points, 3.0, {})
    assert max(exact) < 0.01, exact


@pytest.mark.slow
def test_sim_and_can_give_the_same_trial_costs_over_the_box() -> None:
    """21 stiffnesses spanning the box, K = 0 and 400 among them: the shipped simulator
    costs what the CAN device costs (to the bit), an exact one within 1 %."""
    rng = np.random.default_rng(13)
    points = [(0.0, 0.0), (400.0, 400.0), (0.0, 400.0), (400.0, 0.0), (200.0, 200.0)]
    points += [(float(h), float(k)) for h, k in rng.uniform(0.0, 400.0, (16, 2))]
    assert len(points) >= 20
    assert max(_agreement(points, 8.0, shipped_sim_options())) == 0.0
    exact = _agreement(points, 8.0, {})
    assert max(exact) < 0.01, exact


@pytest.mark.parametrize("hip, knee", [(400.0, 400.0), (0.0, 0.0), (330.0, 70.0)])
def test_with_the_buss_resolution_sim_and_can_give_the_same_samples(hip: float,
                                                                     knee: float) -> None:
    """The simulator measuring the pose and applying the torque in the exo_h3 profile's
    steps is the CAN device in lock-step, bit for bit: the same angles, references,
    errors and torques, so the same costs — also at K = 400, where the loop chatters and
    without the steps a 10⁻⁴ rad difference grows to percents of the cost."""
    context = can_context(seed=1, limit_overrides=PATIENT_LIMITS, **PATIENT_OPTIONS)
    can = CanExoskeleton(context)
    sim = SimulatedExoskeleton(dataclasses.replace(context, options=dict(WIRE)))
    k = np.array([[hip, knee], [50.0, 50.0]])
    try:
        out = []
        for driver in (can, sim):
            driver.start_day(1, None)
            result = driver.run_trial(TrialCommand("t", 4.0, k, True, 7))
            assert result.completed, result.fault
            out.append(result.samples)
        a, b = out
        for field in ("angle", "reference", "tracking_error", "torque"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
        assert can.state()["firmware"] == sim.state()["model"]
    finally:
        can.close()
        sim.close()


def test_the_resolution_is_what_a_bus_carries() -> None:
    """The measured pose is the pose rounded to the step, half to even (a DBC signal's
    encode, then decode); the participant's torque likewise; 0 is exact."""
    k = np.array([[300.0, 250.0], [50.0, 50.0]])
    exact = closed_loop(k, duration_s=3.0)._block(0, 300)
    stepped = TrialSimulation(draw_participant(1), TABLES, CONTROLLER, 40.0, 100.0, 0, k, True,
                              3.0, 5, SimState(), ramp_s=1.0, angle_resolution=1e-4,
                              torque_resolution=0.01)
    block = stepped.run()
    np.testing.assert_array_equal(block.angle[0], np.round(exact.angle[0] / 1e-4) * 1e-4)
    assert np.all(np.round(block.angle / 1e-4) * 1e-4 == block.angle)
    assert not np.array_equal(block.angle, exact.angle)
    # the commanded torque is recorded; the participant walks the applied (stepped) one
    open_ = TrialSimulation(draw_participant(1), TABLES, None, 40.0, 100.0, 0, k, True, 3.0, 5,
                            SimState())
    walked = [open_.pose]
    for n in range(299):
        walked.append(open_.step(np.round(block.torque[n] / 0.01) * 0.01))
    np.testing.assert_array_equal(np.round(np.array(walked) / 1e-4) * 1e-4, block.angle)


def _first_generation(cli: CLI, device: str, *extra: str) -> list[float]:
    patient = [*PATIENT_CLI]
    if device == "exo_h3":
        patient += ["device.options.heartbeat_timeout_s=5",
                    "device.options.simulated_firmware.host_heartbeat_timeout_s=5"]
    run = cli.run("+participant=S1", f"device={device}", "protocol=quick",
                  "protocol.sequence=[familiarisation,optimisation]",
                  "protocol.optimisation.bouts_per_day=1", *patient, *extra,
                  f"data_dir={cli.data / device}")
    assert run.returncode == 0, run.stderr[-2000:]
    table = cli.data / device / "quick" / "S1" / "trials.csv"
    with Path(table).open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["generation"] == "1"]
    assert len(rows) >= 4
    return [float(r["cost"]) for r in rows]


SHORT = ["protocol.familiarisation.duration_s=4", "protocol.optimisation.trial_s=3",
         "protocol.optimisation.discard_s=1"]


@pytest.mark.slow
def test_a_first_generation_is_the_same_on_sim_and_can(cli: CLI) -> None:
    """``device=sim`` as shipped (the bus's steps, ``devices/sim.yaml``) against
    ``device=exo_h3``. An exact simulator differs at S1's K_knee = 400 by 1.8-6.5 %:
    there the loop saturates and chatters (B = 10·√K through the 8 Hz filter), and a
    10⁻⁶ relative change of the dead band alone moves the trial's cost by 3 % on
    device=sim; the bus's 10⁻⁴ rad steps are far more than that."""
    sim = np.array(_first_generation(cli, "sim", *SHORT))
    can = np.array(_first_generation(cli, "exo_h3", *SHORT))
    assert np.all(np.abs(can - sim) / sim < 0.01), (sim, can)


@pytest.mark.slow
def test_a_first_generation_of_a_quick_day_is_the_same_on_sim_and_can(cli: CLI) -> None:
    sim = np.array(_first_generation(cli, "sim"))
    can = np.array(_first_generation(cli, "exo_h3"))
    assert np.all(np.abs(can - sim) / sim < 0.01), (sim, can)


# -- journals of the previous model ----------------------------------------------------------
def test_a_journal_of_the_previous_model_is_refused_in_one_line() -> None:
    context = dataclasses.replace(can_context(seed=1), options={})
    driver = SimulatedExoskeleton(context)
    old = {"version": STATE_VERSION - 1, "participant_seed": 1, "model": SimState().to_dict()}
    with pytest.raises(UserError) as info:
        driver.start_day(1, old)
    message = str(info.value)
    assert "\n" not in message and "model changed" in message
    driver.start_day(1, driver.state())  # the current release's state resumes


def test_a_can_journal_of_the_former_firmware_participant_is_refused_in_one_line() -> None:
    driver = CanExoskeleton(can_context(seed=1))
    try:
        with pytest.raises(UserError) as info:
            driver.start_day(1, {"firmware": SimState().to_dict()})  # no firmware_model
        assert "\n" not in str(info.value) and "earlier release" in str(info.value)
        driver.start_day(1, driver.state())  # the current release's state resumes
        assert driver.state()["firmware_model"] == 2
    finally:
        driver.close()


# -- the steps are part of a study's configuration -----------------------------------------
def test_a_study_resumed_with_other_steps_is_a_configuration_change(tmp_path: Path) -> None:
    """Resuming a simulated study with other steps changes its participant: refused with
    the keys named (engine/drift.py), unless accepted; a study begun before the steps
    existed was exact and resumes with both 0 as before."""
    from hilo_protocol.engine.drift import diff_settings, optimisation_settings
    from tests.test_engine import app_for

    def settings(*overrides: str) -> dict:
        app = app_for(tmp_path, "device.driver=sim", *overrides)
        return optimisation_settings(app, PATH, SimulatedExoskeleton.outcome_options)

    shipped = settings()
    exact = settings(*(f"++device.options.{k}=0.0" for k in WIRE))
    assert diff_settings(exact, shipped) == [
        "device.options.angle_resolution_rad: 0.0 → 0.0001",
        "device.options.torque_resolution_nm: 0.0 → 0.01"]
    before_steps = {k: v for k, v in exact.items() if not k.startswith("device.options.")}
    assert diff_settings(before_steps, exact) == []
    assert diff_settings(before_steps, shipped) == [
        "device.options.angle_resolution_rad: <absent> → 0.0001",
        "device.options.torque_resolution_nm: <absent> → 0.01"]
    assert not any(k.startswith("device.options.")
                   for k in optimisation_settings(app_for(tmp_path), PATH))  # no such driver
