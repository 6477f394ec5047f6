"""The simulated participant and exoskeleton: determinism, outputs, and calibration."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hilo_protocol.clock import SimulatedClock
from hilo_protocol.controller import ControllerSettings
from hilo_protocol.core_types import SampleBlock, TrialCommand
from hilo_protocol.cost import CostWeights, Normalisation, kept_samples, trial_cost
from hilo_protocol.device_context import DeviceContext, DeviceLimits
from hilo_protocol.drivers.sim import SimulatedExoskeleton
from hilo_protocol.reference_path import NORMATIVE_FOURIER, path_from_fourier
from hilo_protocol.sim import SimState, draw_participant, expected_cost, true_optimum
from hilo_protocol.sim.participant import MODELS
from hilo_protocol.sim.truth import practised_state

PATH = path_from_fourier(NORMATIVE_FOURIER, 1000)
DEAD_BAND = np.radians(1.0)
#: The paper's weights under the calibrated reading of Eq. 1 (the shipped config's).
WEIGHTS = CostWeights(normalisation=Normalisation.SQUARED)
FIELDS = ("time_s", "angle", "reference", "tracking_error", "torque", "phase")


def make_context(seed: int = 1, trained_leg: str = "right", realtime: bool = False,
                 clock: SimulatedClock | None = None, model: str = "tracking",
                 **options: object) -> DeviceContext:
    return DeviceContext(
        participant_id=f"P{seed}", participant_seed=seed, trained_leg=trained_leg,
        reference_path=PATH,
        controller=ControllerSettings(dead_band_rad=DEAD_BAND, critical_damping=10,
                                      torque_limit=40),
        limits=DeviceLimits(400, 40), rate_hz=100.0, clock=clock or SimulatedClock(),
        realtime=realtime, options=dict(options), participant_model=model,
    )


def command(i: int, knee_hip: tuple[float, float] = (200.0, 300.0), assisted: bool = True,
            duration_s: float = 60.0, trained_index: int = 1) -> TrialCommand:
    k = np.full((2, 2), 50.0)
    k[trained_index] = knee_hip
    return TrialCommand(step_id=f"t{i}", duration_s=duration_s, stiffness=k,
                        assisted=assisted, seed=1000 + i)


def driver(seed: int = 1, state: dict | None = None, day: int = 1,
           **kwargs: object) -> SimulatedExoskeleton:
    d = SimulatedExoskeleton(make_context(seed, **kwargs))  # type: ignore[arg-type]
    d.start_day(day, state)
    return d


def cost_of(result, trained_index: int = 1) -> float:
    s = result.samples
    keep = kept_samples(s.time_s, 15.0)
    return trial_cost(s.torque[keep][:, trained_index], s.tracking_error[keep][:, trained_index],
                      result.stiffness.ravel(), WEIGHTS).total


def assert_same_samples(a: SampleBlock, b: SampleBlock) -> None:
    for name in FIELDS:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


# -- determinism ---------------------------------------------------------------------------
def test_participant_is_a_pure_function_of_its_seed():
    a, b = draw_participant(7), draw_participant(7)
    assert a.stride_time_s == b.stride_time_s
    assert np.array_equal(a.mismatch_shape, b.mismatch_shape)
    assert draw_participant(8).stride_time_s != a.stride_time_s
    for model, ranges in MODELS.items():
        person = draw_participant(7, model)
        assert person.model == model
        for name, bounds in ranges.items():
            value = getattr(person, name)
            pairs = bounds if isinstance(bounds[0], tuple) else (bounds, bounds)
            values = value if isinstance(value, tuple) else (value, value)
            for v, (lo, hi) in zip(values, pairs, strict=True):
                assert lo <= v <= hi, (model, name)


def test_restored_state_reproduces_the_next_trial_bit_for_bit():
    uninterrupted = driver()
    uninterrupted.run_trial(command(1))
    saved = json.loads(json.dumps(uninterrupted.state()))  # what the journal holds
    second = uninterrupted.run_trial(command(2))

    resumed = driver(state=saved)
    assert resumed.state() == saved
    assert_same_samples(resumed.run_trial(command(2)).samples, second.samples)
    assert resumed.state() == uninterrupted.state()


def digest(samples: SampleBlock) -> str:
    h = hashlib.sha256()
    for name in FIELDS:
        h.update(np.ascontiguousarray(getattr(samples, name)).tobytes())
    return h.hexdigest()


RESUME_IN_A_NEW_PROCESS = """
import json, sys
sys.path.insert(0, {tests!r})
from test_sim import command, digest, driver
state = json.loads(sys.stdin.read())
print(digest(driver(seed=2, state=state).run_trial(command(2)).samples))
"""


def test_a_new_process_resumes_bit_for_bit():
    first = driver(seed=2)
    first.run_trial(command(1))
    state = json.dumps(first.state())
    expected = digest(first.run_trial(command(2)).samples)
    script = RESUME_IN_A_NEW_PROCESS.format(tests=str(Path(__file__).parent))
    out = subprocess.run([sys.executable, "-c", script], input=state, capture_output=True,
                         text=True, check=True, timeout=120)
    assert out.stdout.strip() == expected


def test_state_is_plain_json():
    d = driver()
    d.run_trial(command(1, duration_s=20.0))
    d.rest(300.0)
    state = d.state()
    assert json.loads(json.dumps(state)) == state
    assert state["participant_seed"] == 1


def test_blocks_do_not_change_the_samples_and_arrive_in_order():
    seen: list[SampleBlock] = []
    a = driver(block_s=1.0).run_trial(command(3, duration_s=10.0), seen.append)
    b = driver(block_s=3.7).run_trial(command(3, duration_s=10.0))
    assert_same_samples(a.samples, b.samples)
    assert [len(block) for block in seen] == [100] * 10
    assert_same_samples(SampleBlock.concatenate(seen), a.samples)


def test_an_aborted_trial_leaves_the_state_and_repeats_exactly():
    d = driver()
    before = d.state()

    def abort_after_two(block: SampleBlock) -> None:
        if block.time_s[0] >= 1.0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        d.run_trial(command(4), abort_after_two)
    assert d.state() == before
    assert_same_samples(d.run_trial(command(4)).samples, driver().run_trial(command(4)).samples)


# -- outputs -------------------------------------------------------------------------------
def test_samples_have_the_documented_shapes_and_units():
    result = driver().run_trial(command(5, duration_s=20.0))
    s = result.samples
    n = 2000
    assert len(s) == n
    assert np.allclose(s.time_s, np.arange(n) / 100.0)
    for name in ("angle", "reference", "tracking_error", "torque"):
        assert getattr(s, name).shape == (n, 2, 2)
        assert np.all(np.isfinite(getattr(s, name)))
    assert np.all((s.phase >= 0.0) & (s.phase < 1.0))
    assert np.degrees(np.abs(s.angle)).max() < 120.0  # radians, plausible gait angles
    error = s.reference - s.angle
    expected = np.sign(error) * np.maximum(np.abs(error) - DEAD_BAND, 0.0)
    assert np.allclose(s.tracking_error, expected, atol=1e-12)
    # the reference point lies on the path: within a vertex spacing of its closest vertex
    ref = s.reference.reshape(-1, 2)
    nearest = PATH.closest_point(ref[::17])
    assert np.degrees(np.hypot(*(nearest - ref[::17]).T)).max() < 0.4
    assert np.array_equal(result.stiffness, command(5).stiffness)
    assert np.allclose(result.damping, 10.0 * np.sqrt(command(5).stiffness))


def test_phase_is_the_trained_legs_and_the_other_leg_is_half_a_cycle_behind():
    for trained in ("left", "right"):
        index = 0 if trained == "left" else 1
        s = driver(trained_leg=trained).run_trial(command(6, trained_index=index)).samples
        knee = s.angle[:, :, 1]
        # the knee flexion peaks in swing, at ~72 % of the path's cycle
        peaks = [i for i in range(1, len(s) - 1)
                 if knee[i, index] > np.radians(45) and knee[i - 1, index] < knee[i, index]
                 >= knee[i + 1, index]]
        assert len(peaks) > 30
        # (the participant's own deviation and stride variation move single peaks)
        off = np.abs(s.phase[peaks] - 0.75)
        assert np.median(off) < 0.08 and np.percentile(off, 90) < 0.15, off
        other = knee[:, 1 - index] - knee[:, 1 - index].mean()
        mine = knee[:, index] - knee[:, index].mean()
        lag = max(range(150), key=lambda k: float(np.dot(mine[: 5800], other[k : k + 5800])))
        stride = draw_participant(1).stride_time_s * 100
        assert abs(lag - stride / 2) < 0.1 * stride


def test_no_assistance_means_no_torque():
    result = driver().run_trial(command(7, assisted=False))
    assert not np.any(result.samples.torque)
    assert not np.any(result.stiffness) and not np.any(result.damping)
    assert np.abs(result.samples.tracking_error).max() > 0.0


def test_torque_stays_within_the_limit():
    result = driver().run_trial(command(8, knee_hip=(400.0, 400.0)))
    torque = result.samples.torque
    assert np.abs(torque).max() <= 40.0 + 1e-12
    assert np.abs(torque).max() > 5.0


def test_realtime_paces_blocks_on_the_clock_and_rehearsal_never_sleeps():
    clock = SimulatedClock()
    times: list[float] = []
    d = driver(realtime=True, clock=clock, block_s=2.0)
    d.run_trial(command(9, duration_s=10.0), lambda block: times.append(clock.now()))
    assert times == pytest.approx([2.0, 4.0, 6.0, 8.0, 10.0])
    fast = SimulatedClock()
    driver(clock=fast).run_trial(command(9, duration_s=10.0))
    driver(clock=fast).rest(300.0)
    assert fast.now() == 0.0


def test_days_follow_in_order_and_belong_to_one_participant():
    d = driver()
    d.run_trial(command(10, duration_s=120.0))
    state = d.state()
    assert state["model"]["learn_fast"] > 0.0
    with pytest.raises(ValueError, match="day"):
        driver(state=json.loads(json.dumps({**state, "model": {**state["model"], "day": 3}})),
               day=2)
    with pytest.raises(ValueError, match="seed"):
        driver(seed=2, state=state)
    next_day = driver(state=state, day=2).state()["model"]
    assert next_day["day"] == 2 and next_day["learn_fast"] == 0.0 and next_day["fatigue"] == 0.0
    assert 0.0 < next_day["learn_slow"] < state["model"]["learn_slow"]


# -- calibration (the paper's findings, loosely) ------------------------------------------
@pytest.mark.slow
def test_most_participants_have_an_interior_optimum_with_the_knee_stiffer():
    # V1–V6 (n_trials=1): (394, 375), (125, 281), (113, 269), (344, 138), (0, 344),
    # (19, 94) Nm/rad — bench/bench_calibration.py measures the same over 50 participants
    ctx = make_context()
    optima = [true_optimum(seed, ctx, n_trials=1)[0] for seed in range(1, 7)]
    assert sum(knee > hip for hip, knee in optima) >= 4, optima
    assert sum(knee > 200 for _, knee in optima) >= 4, optima
    assert (0.0, 0.0) not in optima, optima


def test_trial_to_trial_noise_is_moderate():
    for seed in (1, 3):
        d = driver(seed)
        d.run_trial(command(0))  # adapted to the stiffness
        state = d.state()
        costs = []
        for i in range(8):
            d = driver(seed, state=state)
            costs.append(cost_of(d.run_trial(command(20 + i))))
        cv = np.std(costs) / np.mean(costs)
        assert 0.03 < cv < 0.35, (seed, cv)


def test_each_joint_needs_some_stiffness():
    ctx = make_context(3)
    interior = expected_cost(3, (150.0, 300.0), ctx, n_trials=1)
    assert interior < expected_cost(3, (0.0, 300.0), ctx, n_trials=1)
    assert interior < expected_cost(3, (150.0, 0.0), ctx, n_trials=1)


def test_cost_falls_within_day_one_and_day_two_starts_lower():
    for seed in (1, 5):
        d = driver(seed)
        costs = []
        for i in range(21):
            costs.append(cost_of(d.run_trial(command(i))))
            if i % 7 == 6:
                d.rest(300.0)
        assert np.mean(costs[-5:]) < np.mean(costs[1:6])
        day2 = driver(seed, state=d.state(), day=2)
        assert cost_of(day2.run_trial(command(0))) < costs[0]


def test_fatigue_rises_while_walking_and_recovers_at_rest():
    d = driver(4)
    for i in range(6):
        d.run_trial(command(i, duration_s=180.0))
    tired = d.state()["model"]["fatigue"]
    assert tired > 0.05
    d.rest(600.0)
    assert d.state()["model"]["fatigue"] < 0.7 * tired
    ctx = make_context(4)
    fresh = practised_state()
    worn = practised_state()
    worn.fatigue = 0.5
    assert expected_cost(4, (150, 300), ctx, n_trials=1, state=worn) > \
        expected_cost(4, (150, 300), ctx, n_trials=1, state=fresh)


def test_what_came_before_changes_the_cost_of_a_stiffness():
    after_none = driver(2)
    after_none.run_trial(command(0, assisted=False))
    after_some = driver(2)
    after_some.run_trial(command(0))
    assert cost_of(after_none.run_trial(command(1))) != pytest.approx(
        cost_of(after_some.run_trial(command(1))), rel=0.02)
    guided = SimState.from_dict(after_some.state()["model"]).guidance[1]
    unguided = SimState.from_dict(after_none.state()["model"]).guidance[1]
    assert guided[1] < unguided[1]


# -- the human models ----------------------------------------------------------------------
def test_the_human_model_is_chosen_by_name():
    tracking, guidance = draw_participant(3), draw_participant(3, "guidance")
    assert tracking.model == "tracking" and guidance.model == "guidance"
    assert tracking.mismatch_deg[1] > tracking.mismatch_deg[0]  # knee range above hip's
    assert guidance.mismatch_deg[0] == guidance.mismatch_deg[1]  # one draw for both
    assert tracking.stride_time_s == guidance.stride_time_s  # drawn first, in one order
    with pytest.raises(ValueError, match="unknown human model 'nope'"):
        draw_participant(3, "nope")
    costs = {}
    for model in MODELS:
        d = driver(3, model=model)
        costs[model] = cost_of(d.run_trial(command(1)))
        assert d.state()["human_model"] == model
    assert costs["tracking"] != pytest.approx(costs["guidance"], rel=0.05)
    ctx = make_context(3, model="guidance")
    assert expected_cost(3, (200, 300), ctx, n_trials=1) == pytest.approx(
        expected_cost(3, (200, 300), make_context(3), n_trials=1, model="guidance"))
