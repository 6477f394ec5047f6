"""The simulated participant and exoskeleton behind the ``sim`` device driver.

The public API (everything outside ``sim/`` imports only these names):

* :class:`TrialSimulation` — one trial of the participant in the exoskeleton: closed loop
  (:meth:`~TrialSimulation.advance`, the simulator) or open loop, given the torque held
  over the next sample (:meth:`~TrialSimulation.step`) or block
  (:meth:`~TrialSimulation.apply`), as the CAN simulated firmware drives it;
* :class:`PathTables` — the reference path prepared for it; :func:`bus_steps` — the
  steps in which a device profile's simulated device measures and applies;
* :class:`Participant`, :func:`draw_participant` — the virtual person's fixed parameters,
  under one of the human models :data:`MODELS` (default :data:`DEFAULT_MODEL`);
* :class:`SimState` and :func:`rest_update`, :func:`overnight_update` — what evolves
  between trials, rests and days;
* :func:`expected_cost`, :func:`expected_terms`, :func:`true_optimum` — the truth of a
  participant.

Inside: :mod:`~hilo_protocol.sim.model` (the model, read its docstring first),
:mod:`~hilo_protocol.sim.trial` and :mod:`~hilo_protocol.sim.loop` (one trial; the human
terms of the compiled loop are in one block there), :mod:`~hilo_protocol.sim.truth`.
"""

from hilo_protocol.sim.model import SimState, overnight_update, rest_update
from hilo_protocol.sim.participant import DEFAULT_MODEL, MODELS, Participant, draw_participant
from hilo_protocol.sim.path_search import PathTables
from hilo_protocol.sim.trial import TrialSimulation, bus_steps
from hilo_protocol.sim.truth import expected_cost, expected_terms, true_optimum

__all__ = ["DEFAULT_MODEL", "MODELS", "Participant", "PathTables", "SimState",
           "TrialSimulation", "bus_steps", "draw_participant", "expected_cost", "expected_terms",
           "overnight_update", "rest_update", "true_optimum"]
