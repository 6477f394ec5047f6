"""A trial that lost more of its samples than ``device.limits.max_lost_fraction`` allows
is not completed (a device fault, re-run on resume), whatever the driver."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from hilo_protocol.core_types import SampleBlock, TrialCommand, TrialResult
from hilo_protocol.device_context import DeviceLimits
from hilo_protocol.drivers.base import BlockCallback
from hilo_protocol.drivers.sim import SimulatedExoskeleton
from hilo_protocol.errors import UserError
from tests.test_sim import command, make_context

N = 1000  # a 10-s trial at 100 Hz


class LosingDevice(SimulatedExoskeleton):
    """The simulator, but the trial comes back without ``lose`` of its samples."""

    lose = 0

    def _run_trial(self, command: TrialCommand, on_block: BlockCallback | None) -> TrialResult:
        result = super()._run_trial(command, on_block)
        keep = np.ones(len(result.samples), dtype=bool)
        keep[np.linspace(1, len(keep) - 2, self.lose).astype(int)] = False  # spread out
        samples = result.samples
        result.samples = SampleBlock(*(getattr(samples, f.name)[keep]
                                       for f in dataclasses.fields(SampleBlock)))
        return result


def run(lose: int, fraction: float | None = None) -> TrialResult:
    context = make_context()
    if fraction is not None:
        context = dataclasses.replace(context, limits=dataclasses.replace(
            context.limits, max_lost_fraction=fraction))
    device = LosingDevice(context)
    device.lose = lose
    device.start_day(1, None)
    try:
        return device.run_trial(command(1, duration_s=N / 100.0))
    finally:
        device.close()


def test_a_whole_trial_lost_nothing() -> None:
    result = run(0)
    assert result.completed and result.fault is None
    assert result.diagnostics["lost_samples"] == 0
    assert len(result.samples) == N


@pytest.mark.parametrize("fraction", [0.05, 0.01, 0.0])
def test_up_to_the_fraction_is_completed_one_more_is_not(fraction: float) -> None:
    allowed = math.floor(fraction * N)
    within = run(allowed, fraction)
    assert within.completed, within.fault
    assert within.diagnostics["lost_samples"] == allowed
    beyond = run(allowed + 1, fraction)
    assert not beyond.completed
    assert beyond.diagnostics["lost_samples"] == allowed + 1
    assert beyond.fault is not None
    assert beyond.fault.startswith(f"lost {allowed + 1} of {N} samples")
    assert "device.limits.max_lost_fraction" in beyond.fault


def test_the_default_allows_five_percent() -> None:
    assert DeviceLimits(400, 40).max_lost_fraction == 0.05
    assert run(50).completed and not run(51).completed


def limits_config(**changes: object) -> SimpleNamespace:
    values = dict(max_stiffness=400.0, max_torque_nm=40.0, hip_angle_deg=[-60.0, 140.0],
                  knee_angle_deg=[-30.0, 140.0], max_velocity_deg_s=1500.0,
                  state_timeout_s=0.1, loop_timeout_s=0.1, ramp_s=1.0,
                  max_lost_fraction=0.05)
    values.update(changes)
    return SimpleNamespace(**values)


@pytest.mark.parametrize("bad", [1.0, -0.01, math.nan, math.inf])
def test_a_fraction_outside_zero_to_one_is_refused_naming_the_key(bad: float) -> None:
    with pytest.raises(UserError, match=r"device\.limits\.max_lost_fraction"):
        DeviceLimits.from_config(limits_config(max_lost_fraction=bad))
    assert DeviceLimits.from_config(limits_config(max_lost_fraction=0.2)
                                    ).max_lost_fraction == 0.2
