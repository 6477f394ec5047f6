"""Optimisers behind an ask/tell seam; the engine uses only this package, never ``cma``.

``make_optimizer(settings, seed)`` builds one by ``settings.name`` (``"cmaes"``);
``Optimizer.load(data)`` restores any optimiser from its :meth:`Optimizer.save` bytes.
Implementations are imported lazily, so importing this package does not import pycma.
"""

from hilo_protocol.optimizer.base import (
    SNAPSHOT_FORMAT_VERSION,
    Candidate,
    Optimizer,
    OptimizerSettings,
    available_optimizers,
    make_optimizer,
    optimizer_class,
    pack_snapshot,
)

__all__ = [
    "SNAPSHOT_FORMAT_VERSION",
    "Candidate",
    "Optimizer",
    "OptimizerSettings",
    "available_optimizers",
    "make_optimizer",
    "optimizer_class",
    "pack_snapshot",
]
