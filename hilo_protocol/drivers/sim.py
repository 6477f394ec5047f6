"""The simulated device: a virtual participant walking in a simulated exoskeleton.

The model is described in :mod:`hilo_protocol.sim.model`; the participant is drawn from
``context.participant_seed`` (:func:`hilo_protocol.sim.participant.draw_participant`).

Determinism (the crash-resume promise): a trial's samples are a pure function of the
participant seed, the command (its ``seed`` gives all the trial's randomness) and the
state before it. :meth:`state` returns that state as plain JSON types;
:meth:`start_day` restores it, so a process that restores a recorded state and runs the
same command produces bit-identical samples to one that never stopped. The state is
committed only when a trial completes: a trial aborted part-way (an exception from
``on_block``) leaves it untouched, and its re-run repeats exactly.

Options (``context.options``, from the device profile):

* ``block_s`` (default 1.0): samples are delivered to ``on_block`` in blocks this long.
* ``angle_resolution_rad``, ``torque_resolution_nm`` (default 0: exact): the steps in
  which the simulated device measures the pose and applies the torque. A CAN bus carries
  both in steps (the ``exo_h3`` profile: 10⁻⁴ rad and 0.01 Nm, which the shipped
  ``devices/sim.yaml`` sets too; :func:`hilo_protocol.sim.bus_steps`); with them here
  a trial on ``device=sim`` gives the samples of the same trial on ``device=exo_h3`` in
  lock-step bit for bit (``tests/test_one_model.py``; docs/simulator.md).

A trial's samples are simulated at once (one call of the compiled loop,
:mod:`hilo_protocol.sim.loop`) and handed out block by block, paced at wall-clock speed
with ``realtime``; :attr:`TrialResult.samples` is the whole trial and each block a view
of it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hilo_protocol.drivers.base import (
    BlockCallback,
    DeviceContext,
    DeviceDriver,
    SampleBlock,
    TrialCommand,
    TrialResult,
)
from hilo_protocol.errors import UserError
from hilo_protocol.sim import (
    PathTables,
    SimState,
    TrialSimulation,
    bus_steps,
    draw_participant,
    overnight_update,
    rest_update,
)

#: Version of :meth:`SimulatedExoskeleton.state`: its layout *and* the model that made it.
#: 2: one model — the sampled-data controller (filtered error rate, torque held over the
#: period), the exact closest point of the path, the envelope's torque ramp.
STATE_VERSION = 2
#: What changed in each version, for the message that refuses an older journal.
MODEL_CHANGES = {
    1: "the simulator's model changed in this release (one sampled-data controller and "
       "path tracker shared with the CAN driver)",
}


#: The sim driver's options and their defaults (module docstring).
OPTIONS = {"block_s": 1.0, "angle_resolution_rad": 0.0, "torque_resolution_nm": 0.0}


class SimulatedExoskeleton(DeviceDriver):
    """The ``sim`` driver: the virtual participant of ``context.participant_seed``."""

    name = "sim"
    outcome_options = ("angle_resolution_rad", "torque_resolution_nm")

    @classmethod
    def check_profile(cls, options: dict[str, Any], limits: Any, realtime: bool,
                      rate_hz: float = 100.0) -> None:
        """Refuse an unknown option, or one that is not a number in its range."""
        for key, value in options.items():
            if key not in OPTIONS:
                raise UserError(f"device.options.{key}: not an option of the sim driver "
                                f"(it has {', '.join(OPTIONS)})")
            low = 1.0 / rate_hz if key == "block_s" else 0.0
            if (isinstance(value, bool) or not isinstance(value, int | float)
                    or not math.isfinite(value) or value < low
                    or (key != "block_s" and value > 1.0)):
                bound = f">= {low:g}" if key == "block_s" else "in [0, 1]"
                raise UserError(f"device.options.{key}: expected a number {bound}, got "
                                f"{value!r}")

    def __init__(self, context: DeviceContext) -> None:
        super().__init__(context)
        self.participant = draw_participant(context.participant_seed,
                                            context.participant_model)
        self.tables = PathTables.cached(context.reference_path)
        self.model_state = SimState()
        self.torque_enabled = False

    # -- state ---------------------------------------------------------------------------
    def _start_day(self, day: int, state: dict[str, Any] | None) -> None:
        day = int(day)
        if state is None:
            self.model_state = SimState(day=day)
            return
        version = state.get("version")
        if version != STATE_VERSION:
            change = MODEL_CHANGES.get(version) if isinstance(version, int) else None
            if change is not None:
                raise UserError(f"sim driver: this participant's journal was written by an "
                                f"earlier release (sim state version {version}, now "
                                f"{STATE_VERSION}): {change}, so the participant's recorded "
                                "state cannot carry over — finish the study with that release "
                                "or start the participant again in a new data folder")
            raise UserError(f"sim driver: unknown state version {version!r} in the journal "
                            f"(this release writes {STATE_VERSION})")
        if int(state["participant_seed"]) != int(self.context.participant_seed):
            raise ValueError(f"sim driver: the recorded state is of participant seed "
                             f"{state['participant_seed']}, not {self.context.participant_seed}")
        # the state's layout is the same for every human model (``human_model`` records
        # which one wrote it; a change of participant.model is a journaled config change)
        restored = SimState.from_dict(state["model"])
        if day < restored.day:
            raise ValueError(f"sim driver: day {day} comes before the recorded day "
                             f"{restored.day}")
        if day > restored.day:
            restored = overnight_update(restored, day - restored.day)
        self.model_state = restored

    def _state(self) -> dict[str, Any]:
        return {
            "version": STATE_VERSION,
            "participant_seed": int(self.context.participant_seed),
            "human_model": self.participant.model,
            "model": self.model_state.to_dict(),
        }

    # -- trials and rests ----------------------------------------------------------------
    def _run_trial(self, command: TrialCommand, on_block: BlockCallback | None) -> TrialResult:
        ctx = self.context
        angle_step, torque_step = bus_steps(ctx.options)
        sim = TrialSimulation(
            self.participant, self.tables, ctx.controller,
            torque_limit=min(ctx.controller.torque_limit, ctx.limits.max_torque),
            rate_hz=ctx.rate_hz, trained_index=ctx.trained_index,
            stiffness=np.asarray(command.stiffness, dtype=float), assisted=command.assisted,
            duration_s=command.duration_s, seed=command.seed, state=self.model_state,
            ramp_s=ctx.limits.ramp_s,
            angle_resolution=angle_step, torque_resolution=torque_step,
        )
        block_n = max(round(float(ctx.options.get("block_s", 1.0)) * ctx.rate_hz), 1)
        start = ctx.clock.now()
        self.torque_enabled = command.assisted
        try:
            # every sample in one call of the compiled loop (the samples do not depend on
            # the blocking), then handed out block by block as views of the whole
            samples = sim.run()
            n = len(samples)
            for i in range(0, n, block_n):
                j = min(i + block_n, n)
                block = _view(samples, i, j)
                if ctx.realtime:  # the block is complete when its last sample's time is
                    ctx.clock.sleep(start + j / ctx.rate_hz - ctx.clock.now())
                if on_block is not None:
                    on_block(block)
        finally:
            self.torque_enabled = False
        # the state is committed only now: a trial cut short by on_block leaves it as it was
        assert sim.final_state is not None
        self.model_state = sim.final_state
        return TrialResult(
            samples=samples,
            stiffness=sim.stiffness.copy(),
            damping=sim.damping.copy(),
        )

    def _rest(self, duration_s: float) -> None:
        """Recovery during a break: fatigue falls, co-adaptation relaxes (no sleeping)."""
        self.model_state = rest_update(self.model_state, self.participant, duration_s)

    def _safe_state(self) -> None:
        """Nothing to command: the simulated device applies torque only inside a trial."""
        self.torque_enabled = False


def _view(block: SampleBlock, start: int, stop: int) -> SampleBlock:
    """Samples ``start .. stop-1`` of ``block``, as views (no copies)."""
    return SampleBlock(time_s=block.time_s[start:stop], angle=block.angle[start:stop],
                       reference=block.reference[start:stop],
                       tracking_error=block.tracking_error[start:stop],
                       torque=block.torque[start:stop], phase=block.phase[start:stop])
