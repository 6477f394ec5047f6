"""A tiny deterministic driver for engine tests (no participant model, instant)."""

from __future__ import annotations

from typing import Any

import numpy as np

from hilo_protocol.controller import damping
from hilo_protocol.core_types import BlockCallback, SampleBlock, TrialCommand, TrialResult
from hilo_protocol.drivers.base import DeviceDriver


class FakeExoskeleton(DeviceDriver):
    """Tracking error falls with stiffness, torque rises with it; noise from the seed."""

    name = "fake"

    def __init__(self, context: Any) -> None:
        super().__init__(context)
        self.trials = 0
        self.rested = 0.0
        self.safe_calls = 0

    def _start_day(self, day: int, state: dict[str, Any] | None) -> None:
        state = state or {}
        self.trials = int(state.get("trials", 0))
        self.rested = float(state.get("rested", 0.0))

    def _state(self) -> dict[str, Any]:
        return {"trials": self.trials, "rested": self.rested}

    def _run_trial(self, command: TrialCommand, on_block: BlockCallback | None) -> TrialResult:
        rng = np.random.default_rng(command.seed)
        n = round(command.duration_s * self.context.rate_hz)
        t = np.arange(n) / self.context.rate_hz
        k = command.stiffness
        err = 0.05 / (1.0 + k / 150.0) * (1 + 0.1 * rng.standard_normal((n, 2, 2)))
        torque = self.clamp_torque(k * err) if command.assisted else np.zeros((n, 2, 2))
        angle = np.zeros((n, 2, 2)) + 0.3
        block = SampleBlock(t, angle, angle + err, err, torque, (t % 1.2) / 1.2)
        if on_block is not None:
            on_block(block)
        self.trials += 1
        return TrialResult(block, k.copy(), damping(k, self.context.controller.critical_damping))

    def _rest(self, duration_s: float) -> None:
        self.rested += duration_s

    def _safe_state(self) -> None:
        self.safe_calls += 1
