"""The path controller of the host loop, one sample at a time for both legs.

Nothing of its own: the one tracker (:mod:`hilo_protocol.path_tracker`, the closest point
of the closed piecewise-linear path) and the one sampled-data controller
(:class:`hilo_protocol.controller.ControllerState`: dead band, filtered backward
difference at ``controller.error_rate_cutoff_hz``, ``u = sat(K·Δq + B·Δq̇)``,
``B = c_cr·√K``) — the same arithmetic as the simulator's compiled loop, so a trial on
``device=exo_h3`` with the simulated firmware equals one on ``device=sim`` up to the bus's
quantisation (docs/can.md, "Host controller").
"""

from __future__ import annotations

import numpy as np

from hilo_protocol.controller import ControllerSettings, ControllerState
from hilo_protocol.path_tracker import PathTracker
from hilo_protocol.reference_path import ReferencePath


class HostController:
    """One trial's controller for both legs: :meth:`step` per received sample."""

    def __init__(self, path: ReferencePath, settings: ControllerSettings, rate_hz: float,
                 stiffness: np.ndarray) -> None:
        self.path = path
        self.tracker: PathTracker = path.tracker
        self.settings = settings
        self.state = ControllerState(settings, rate_hz,
                                     np.asarray(stiffness, dtype=float).reshape(2, 2))
        self.stiffness = self.state.stiffness
        self.damping = self.state.damping

    def step(self, angle: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For joint angles (2 legs, 2 joints) [rad]: torque, reference, error, phase (2,).

        The phase is where along the path each leg's reference point is (in ``[0, 1)``).
        """
        q = np.asarray(angle, dtype=float).reshape(2, 2)
        reference, segment, t = self.tracker.closest(q)
        torque, error = self.state.step(q, reference)
        phase = np.mod(segment + t, self.tracker.size) / self.tracker.size
        return torque, reference, error, phase
