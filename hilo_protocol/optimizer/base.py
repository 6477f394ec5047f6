"""The optimiser seam: ask/tell over candidate stiffnesses, with a whole-state snapshot.

The engine talks only to :class:`Optimizer`; it never imports ``cma``. An optimiser is
picked by name from a small registry (:func:`make_optimizer`) — the built-in ones and any
a package publishes as an entry point in the group ``hilo_protocol.optimizers``
(``name = "package.module:Class"``) —, imported lazily, and its
whole state is saved with :meth:`Optimizer.save` and restored bit-exactly with
:meth:`Optimizer.load` (callable on the base class: the snapshot names its optimiser).

Life cycle of one generation::

    candidates = opt.ask()      # λ candidates; asking again before tell returns the same
    ...                         # apply each candidate's ``applied`` stiffness, measure cost
    opt.tell(costs)             # costs in candidate order; the generation is complete

Snapshot format (``save()`` bytes): one ASCII header line
``HILO-OPTIMIZER <format-version> <registry-name>\\n`` followed by the optimiser's payload
(for ``cmaes`` a pickle, see :mod:`hilo_protocol.optimizer.cmaes`). Only load snapshots
you wrote yourself: the payload is a pickle.
"""

from __future__ import annotations

import importlib
import math
import numbers
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from hilo_protocol.plugins import plugin_entry_points

__all__ = [
    "SNAPSHOT_FORMAT_VERSION",
    "Candidate",
    "Optimizer",
    "OptimizerSettings",
    "available_optimizers",
    "make_optimizer",
    "optimizer_class",
]

#: Version of the snapshot header/payload layout written by :meth:`Optimizer.save`.
SNAPSHOT_FORMAT_VERSION = 1
_MAGIC = b"HILO-OPTIMIZER"

#: The built-in optimisers: name → (module, class), imported on first use.
BUILTIN_OPTIMIZERS: dict[str, tuple[str, str]] = {
    "cmaes": ("hilo_protocol.optimizer.cmaes", "CMAESOptimizer"),
    "cmaes_noise": ("hilo_protocol.optimizer.cmaes_noise", "NoiseHandlingCMAESOptimizer"),
    "tpe": ("hilo_protocol.optimizer.tpe", "TPEOptimizer"),
    "surrogate": ("hilo_protocol.optimizer.surrogate", "SurrogateCMAESOptimizer"),
}
#: The entry-point group in which a package adds an optimiser (``name = "module:Class"``;
#: a built-in name cannot be taken).
ENTRY_POINT_GROUP = "hilo_protocol.optimizers"


def _registry() -> dict[str, tuple[str, str]]:
    found = dict(BUILTIN_OPTIMIZERS)
    for name, value in plugin_entry_points(ENTRY_POINT_GROUP):
        module_name, _, class_name = value.partition(":")
        found.setdefault(name, (module_name.strip(), class_name.strip()))
    return found


def _floats(name: str, values: Sequence[float]) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"optimizer.{name} must be a sequence of numbers, got {values!r}") from exc
    if not out or not all(math.isfinite(v) for v in out):
        raise ValueError(f"optimizer.{name} must be non-empty finite numbers, got {values!r}")
    return out


@dataclass(frozen=True)
class OptimizerSettings:
    """Hyperparameters of the optimiser (built by the session from the Hydra config).

    Sequences are normalised to tuples of floats and every value is checked on
    construction; a bad value raises :class:`ValueError` naming the field.
    """

    name: str = "cmaes"  # registry key
    preset: str = "paper"  # "paper": tutorial learning rates (paper's Table I); "pycma"
    popsize: int = 7  # λ, candidates per generation
    sigma0: float = 150.0  # initial step size σ0, Nm/rad
    mean0: tuple[float, ...] = (200.0, 200.0)  # m0, Nm/rad (hip, knee)
    lower: tuple[float, ...] = (0.0, 0.0)  # bounds of the applied stiffness, Nm/rad
    upper: tuple[float, ...] = (400.0, 400.0)
    c_mean: float = 1.0  # c_m, learning rate of the mean
    reevaluations: int = 1  # cmaes_noise: trials of each generation that re-evaluate
    startup_trials: int = 7  # tpe: random trials before the model is used
    surrogate_after: int = 3  # surrogate: generations before the model recommends

    def __post_init__(self) -> None:
        for name in ("mean0", "lower", "upper"):
            object.__setattr__(self, name, _floats(name, getattr(self, name)))
        if isinstance(self.popsize, bool) or not isinstance(self.popsize, int | np.integer):
            raise ValueError(f"optimizer.popsize must be an integer, got {self.popsize!r}")
        object.__setattr__(self, "popsize", int(self.popsize))
        for name in ("reevaluations", "startup_trials", "surrogate_after"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
                raise ValueError(f"optimizer.{name} must be an integer ≥ 0, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name in ("sigma0", "c_mean"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"optimizer.{name} must be a number, got {value!r}")
            object.__setattr__(self, name, float(value))
        self._check()

    def _check(self) -> None:
        n = len(self.mean0)
        if len(self.lower) != n or len(self.upper) != n:
            raise ValueError(f"optimizer.mean0, lower and upper must have the same length "
                             f"(got {n}, {len(self.lower)}, {len(self.upper)})")
        if self.popsize < 2:
            raise ValueError(f"optimizer.popsize must be ≥ 2, got {self.popsize}")
        if not (math.isfinite(self.sigma0) and self.sigma0 > 0):
            raise ValueError(f"optimizer.sigma0 must be a finite number > 0, got {self.sigma0}")
        if not (math.isfinite(self.c_mean) and 0 < self.c_mean <= 1):
            raise ValueError(f"optimizer.c_mean must be in (0, 1], got {self.c_mean}")
        for j, (lo, hi, m) in enumerate(zip(self.lower, self.upper, self.mean0, strict=True)):
            if not lo < hi:
                raise ValueError(f"optimizer.lower[{j}]={lo} must be < optimizer.upper[{j}]={hi}")
            if not lo <= m <= hi:
                raise ValueError(f"optimizer.mean0[{j}]={m} must lie within [{lo}, {hi}]")

    @property
    def dimension(self) -> int:
        """Number of decision variables n (2: hip and knee stiffness)."""
        return len(self.mean0)


@dataclass(frozen=True)
class Candidate:
    """One point of a generation, as sampled and as it is to be applied."""

    generation: int  # 1-based generation number
    index: int  # 0-based index in the population
    sampled: tuple[float, ...]  # what the optimiser sampled (may lie outside the bounds)
    applied: tuple[float, ...]  # stiffness actually applied (always within the bounds)


class Optimizer(ABC):
    """Ask/tell optimiser over bounded stiffness vectors, with a bit-exact snapshot.

    Contract:

    - :meth:`ask` returns the next generation's λ candidates; asking again before
      :meth:`tell` returns the *same* population.
    - :meth:`tell` takes the costs in candidate order (lower is better), all finite;
      a wrong length, a non-finite cost, or no pending population raises
      :class:`ValueError` and leaves the state unchanged.
    - Every ``applied`` stiffness and :attr:`mean` lie within the settings' bounds.
    - :meth:`save` works at any point; ``Optimizer.load(opt.save())`` continues exactly
      as ``opt`` would have, bit for bit.
    """

    #: Registry name written into snapshots.
    name: ClassVar[str]
    _settings: OptimizerSettings
    _seed: int

    def __init__(self, settings: OptimizerSettings, seed: int) -> None:
        """Keep the settings and the seed (:func:`make_optimizer` calls
        ``cls(settings, seed)``); an optimiser's own ``__init__`` calls this first, or
        sets ``_settings`` and ``_seed`` itself."""
        self._settings = settings
        self._seed = int(seed)

    @property
    def settings(self) -> OptimizerSettings:
        """The settings this optimiser was built with."""
        return self._settings

    @property
    def seed(self) -> int:
        """The seed of the optimiser's private random draws."""
        return self._seed

    @abstractmethod
    def ask(self) -> list[Candidate]:
        """The next generation's candidates (the pending ones if already asked)."""

    @abstractmethod
    def tell(self, costs: Sequence[float]) -> None:
        """Complete the pending generation with its costs, in candidate order."""

    @property
    @abstractmethod
    def generation(self) -> int:
        """Number of generations told so far."""

    @property
    @abstractmethod
    def pending(self) -> bool:
        """True between :meth:`ask` and :meth:`tell`."""

    @property
    @abstractmethod
    def mean(self) -> np.ndarray:
        """Distribution mean, within the bounds (the "last mean" the engine applies)."""

    @property
    def recommendation(self) -> np.ndarray:
        """The stiffness this optimiser recommends now, within the bounds.

        What the validation condition ``last_mean`` applies. For CMA-ES it is the mean;
        model-based optimisers override it.
        """
        return self.mean

    def status(self) -> dict[str, float | str]:
        """A few numbers worth showing the operator (journaled with each told generation)."""
        return {}

    # The three below are journaled with each told generation and shown on the console.
    # They describe a sampling distribution (CMA-ES's); an optimiser without one keeps
    # the defaults and need not invent them.
    @property
    def covariance(self) -> np.ndarray:
        """Covariance σ²C (n×n) of the sampling distribution. By default (no such
        distribution) the variance of a uniform draw within the bounds, ``(upper −
        lower)² / 12`` on the diagonal."""
        width = np.asarray(self.settings.upper, float) - np.asarray(self.settings.lower, float)
        return np.diag(width ** 2 / 12.0)

    @property
    def sigma(self) -> float:
        """Overall step size σ. By default ``sqrt(mean(diag(covariance)))``: one spread,
        in the stiffness' units."""
        return float(np.sqrt(np.mean(np.diag(self.covariance))))

    def learning_rates(self) -> dict[str, float | list[float]]:
        """Effective strategy parameters (CMA-ES: weights, mueff, c1, cmu, cc, cs, damps,
        c_mean); by default none."""
        return {}

    @abstractmethod
    def save(self) -> bytes:
        """The whole state as bytes (header + payload), at any point of the life cycle."""

    @classmethod
    def load(cls, data: bytes) -> Optimizer:
        """Restore an optimiser from :meth:`save` bytes.

        Called on the base class it picks the optimiser named in the snapshot's header;
        called on an optimiser's class it restores that optimiser's snapshots, whether or
        not the registry knows it.
        Raises :class:`ValueError` for bytes that are not a readable snapshot.
        """
        name, payload = unpack_snapshot(data)
        if name == getattr(cls, "name", None):  # its own: registered or not (a lab's own)
            return cls._restore(payload)
        target = optimizer_class(name)
        if not issubclass(target, cls):
            raise ValueError(f"the snapshot holds a {name!r} optimiser, not a {cls.__name__}")
        return target._restore(payload)

    @classmethod
    @abstractmethod
    def _restore(cls, payload: bytes) -> Optimizer:
        """Rebuild an instance from the payload that follows the snapshot header."""


def pending_to_state(pending: Sequence[Candidate] | None) -> list[tuple] | None:
    """A pending population as plain tuples for a snapshot payload (None stays None)."""
    return None if pending is None else [
        (c.generation, c.index, c.sampled, c.applied) for c in pending]


def pending_from_state(state: Sequence[Sequence] | None) -> tuple[Candidate, ...] | None:
    """The inverse of :func:`pending_to_state`."""
    return None if state is None else tuple(
        Candidate(generation=g, index=i, sampled=tuple(s), applied=tuple(a))
        for g, i, s, a in state)


def pack_snapshot(name: str, payload: bytes) -> bytes:
    """Prefix ``payload`` with the snapshot header naming optimiser ``name``."""
    return b"%s %d %s\n" % (_MAGIC, SNAPSHOT_FORMAT_VERSION, name.encode("ascii")) + payload


def unpack_snapshot(data: bytes) -> tuple[str, bytes]:
    """Split snapshot bytes into (optimiser name, payload); ValueError if not a snapshot."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ValueError(f"an optimiser snapshot must be bytes, got {type(data).__name__}")
    data = bytes(data)
    head, sep, payload = data.partition(b"\n")
    parts = head.split(b" ")
    if not sep or len(parts) != 3 or parts[0] != _MAGIC:
        raise ValueError("not an optimiser snapshot (missing 'HILO-OPTIMIZER' header)")
    try:
        version = int(parts[1])
        name = parts[2].decode("ascii")
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError("damaged optimiser snapshot header") from exc
    if version != SNAPSHOT_FORMAT_VERSION:
        raise ValueError(f"optimiser snapshot format {version} is not supported "
                         f"(this version reads format {SNAPSHOT_FORMAT_VERSION})")
    return name, payload


def available_optimizers() -> list[str]:
    """Names accepted by :func:`make_optimizer` (``OptimizerSettings.name``): the built-in
    ones and those of the ``hilo_protocol.optimizers`` entry points."""
    return sorted(_registry())


def optimizer_class(name: str) -> type[Optimizer]:
    """The optimiser class registered as ``name``; ValueError listing the names if unknown,
    or naming the entry point that cannot be loaded or is not an :class:`Optimizer`."""
    registry = _registry()
    try:
        module_name, class_name = registry[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown optimizer {name!r}; available: "
                         f"{', '.join(sorted(registry))}") from None
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"optimizer {name!r} ({module_name}:{class_name}) could not be "
                         f"loaded: {exc}") from None
    if not (isinstance(cls, type) and issubclass(cls, Optimizer)):
        raise ValueError(f"optimizer {name!r} ({module_name}:{class_name}) is not a "
                         "subclass of hilo_protocol.optimizer.Optimizer")
    if cls.name != name:
        raise ValueError(f"optimizer {name!r} ({module_name}:{class_name}) calls itself "
                         f"{cls.name!r}: its snapshots would name another optimiser")
    return cls


def make_optimizer(settings: OptimizerSettings, seed: int) -> Optimizer:
    """A fresh optimiser for ``settings`` whose random draws depend only on ``seed``."""
    return optimizer_class(settings.name)(settings, seed)  # type: ignore[call-arg]
