"""Turn validated config objects into the science's value objects."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hilo_protocol.config.schema import AppConfig, PathSource, ReferencePathConfig
from hilo_protocol.controller import ControllerSettings
from hilo_protocol.cost import CostWeights, Normalisation
from hilo_protocol.errors import UserError
from hilo_protocol.reference_path import ReferencePath, load_path_csv, path_from_fourier


def build_reference_path(cfg: ReferencePathConfig) -> ReferencePath:
    """The reference path a config describes, with its comfort adjustments applied."""
    if cfg.points < 10:
        raise UserError(f"invalid config: path.points must be ≥ 10, got {cfg.points}")
    if cfg.source == PathSource.csv:
        if not cfg.csv_file:
            raise UserError("invalid config: path.csv_file is required when path.source=csv")
        path = load_path_csv(Path(cfg.csv_file).expanduser(), cfg.points, cfg.hip_column,
                             cfg.knee_column)
    else:
        if cfg.fourier is None:
            raise UserError("invalid config: path.fourier is required when path.source=fourier")
        for joint in ("hip", "knee"):
            h = getattr(cfg.fourier, joint)
            if len(h.a) != len(h.b) or not h.a:
                raise UserError(f"invalid config: path.fourier.{joint}.a and .b must be "
                                f"non-empty and of equal length, got {len(h.a)} and {len(h.b)}")
        coeffs = {j: {"a0": getattr(cfg.fourier, j).a0, "a": list(getattr(cfg.fourier, j).a),
                      "b": list(getattr(cfg.fourier, j).b)} for j in ("hip", "knee")}
        path = path_from_fourier(coeffs, cfg.points)
    scale = np.array([cfg.scale.hip, cfg.scale.knee])
    offset = np.radians([cfg.offset_deg.hip, cfg.offset_deg.knee])
    if np.array_equal(scale, [1.0, 1.0]) and not offset.any():
        return path
    return ReferencePath(path.points * scale + offset)


def build_controller(app: AppConfig) -> ControllerSettings:
    """Controller settings in the controller's units (radians)."""
    c = app.controller
    return ControllerSettings(
        dead_band_rad=float(np.radians(c.dead_band_deg)),
        critical_damping=c.critical_damping,
        torque_limit=min(c.torque_limit_nm, app.device.limits.max_torque_nm),
        error_rate_cutoff_hz=float(c.error_rate_cutoff_hz),
    )


def build_cost_weights(app: AppConfig) -> CostWeights:
    """Eq. 1's weights and scales."""
    k = app.cost
    return CostWeights(
        w_effort=k.w_effort, w_tracking=k.w_tracking, w_stiffness=k.w_stiffness,
        j_effort_nm=k.j_effort_nm, j_tracking_deg=k.j_tracking_deg,
        j_stiffness_nm_per_rad=k.j_stiffness_nm_per_rad,
        normalisation=Normalisation(k.normalisation),
    )
