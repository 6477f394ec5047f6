"""Optuna's TPE sampler (Tree-structured Parzen Estimator) behind the optimiser seam.

Registry name ``tpe``; a peer of CMA-ES for comparisons. Optuna is imported by this
module only, and this module is imported only when a ``tpe`` optimiser is built or
loaded (``import hilo_protocol.optimizer`` imports neither Optuna nor pycma).

The model. An in-memory Optuna study (minimise) with a seeded
``optuna.samplers.TPESampler(n_startup_trials=startup_trials, multivariate=True,
constant_liar=True)``; the decision variables are ``x0 … x{n−1}`` (hip, knee), each a
``FloatDistribution(lower_j, upper_j)``. While fewer than ``startup_trials`` trials are
complete, Optuna's random sampler draws uniformly from the box; after that the
multivariate TPE model of the completed trials proposes. Optuna counts *completed*
trials, and a bout's own trials are still running while it is asked, so randomness comes
in whole bouts: with ``popsize`` 7 and ``startup_trials`` 7 (or 3) the first bout is
random and the second already model-based.

Mapping onto the engine's bouts. The engine asks a whole bout (one generation of
``popsize`` candidates) before any of its trials is walked, then tells all costs at
once. :meth:`TPEOptimizer.ask` therefore calls ``study.ask()`` ``popsize`` times in a
row; the trials stay RUNNING until :meth:`~TPEOptimizer.tell` calls
``study.tell(trial, cost)`` for each, in candidate order. While a bout is pending, the
*constant liar* (Optuna's setting for batches and parallel workers; set explicitly here,
it is also Optuna 5's default) treats the bout's earlier RUNNING trials as bad, so the
candidates of one bout spread out instead of piling onto the same promising point.
Every candidate lies within the box by construction: ``sampled == applied``.

What the engine reads after each tell:

:attr:`~TPEOptimizer.mean`
    The recommendation an Optuna user takes: ``study.best_params``, the best *observed*
    trial so far (before the first tell: ``mean0``). It is also the ``recommendation``
    (the validation's "last mean"). With noisy costs this is the luckiest measurement,
    not a model estimate — compare it with CMA-ES's mean with that in mind.
:attr:`~TPEOptimizer.sigma`, :attr:`~TPEOptimizer.covariance`
    TPE has no sampling covariance. They report the spread of the last *told* generation:
    the sample covariance (ddof = 1) of its candidates' applied points, and
    ``sigma = sqrt(mean(diag(covariance)))``. Before the first tell they describe the
    uniform distribution on the box the startup trials are drawn from:
    ``diag((upper − lower)² / 12)``.
:meth:`~TPEOptimizer.status`
    What proposes the next bout (``"random (startup)"`` or ``"tpe"``) and the best cost.
:meth:`~TPEOptimizer.learning_rates`
    The sampler's settings (``n_startup_trials``, ``n_ei_candidates``, ``multivariate``,
    ``constant_liar``, ``seed``).

``preset``, ``sigma0``, ``c_mean``, ``reevaluations`` and ``surrogate_after`` are not used.

Randomness: Optuna's samplers keep private ``numpy.random.RandomState`` generators; they
are seeded with a 32-bit seed derived from the optimiser's seed (``SeedSequence(seed)``,
since ``RandomState`` takes seeds < 2³²). numpy's and Python's global random states are
neither read nor advanced, and the sampler sorts parameter names itself, so the
candidates depend only on (settings, seed, the costs told) — in any process.

Optuna's INFO logs ("Trial 3 finished …") and ``ExperimentalWarning`` are silenced while
this module calls Optuna, and only then; the caller's Optuna verbosity is restored.

Snapshot payload (after the header of :mod:`hilo_protocol.optimizer.base`): a pickle
(protocol 5) of a dict with ``settings``, ``seed``, ``optuna_version``, ``generation``,
``study`` (the Optuna ``Study`` with its in-memory storage and its sampler, including the
sampler's random state), ``pending`` (candidate tuples or None), ``pending_numbers`` (the
RUNNING trials' numbers or None) and ``last_points`` (the last told generation's applied
points or None). A pickled in-memory study continues bit-identically (the tests check it,
also in a process with another hash seed). Only load snapshots you wrote yourself;
restoring needs the same Optuna version to be bit-exact.
"""

from __future__ import annotations

import logging
import pickle
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict
from typing import Any, ClassVar

import numpy as np

from hilo_protocol.optimizer import _box
from hilo_protocol.optimizer.base import (
    Candidate,
    Optimizer,
    OptimizerSettings,
    pack_snapshot,
    pending_from_state,
    pending_to_state,
)

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import optuna
    from optuna.distributions import BaseDistribution, FloatDistribution
    from optuna.exceptions import ExperimentalWarning

__all__ = ["OPTUNA_VERSION", "TPEOptimizer"]

log = logging.getLogger(__name__)

OPTUNA_VERSION: str = optuna.__version__
_PICKLE_PROTOCOL = 5
_STUDY_NAME = "hilo-tpe"
#: Candidates TPE scores per sample (Optuna's default, stated so it is part of the config).
_N_EI_CANDIDATES = 24


@contextmanager
def _quiet() -> Iterator[None]:
    """Optuna without INFO logs and ExperimentalWarning, for the duration of the block."""
    level = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(max(level, optuna.logging.WARNING))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ExperimentalWarning)
            yield
    finally:
        optuna.logging.set_verbosity(level)


def optuna_seed(seed: int) -> int:
    """The 32-bit seed of Optuna's samplers for optimiser seed ``seed`` (any int ≥ 0)."""
    return int(np.random.SeedSequence(seed).generate_state(1, dtype=np.uint32)[0])


def _sampler_settings(settings: OptimizerSettings, seed: int) -> dict[str, Any]:
    """Keyword arguments of the ``TPESampler`` for ``settings`` and optimiser ``seed``."""
    return {"n_startup_trials": settings.startup_trials, "n_ei_candidates": _N_EI_CANDIDATES,
            "multivariate": True, "constant_liar": True, "seed": optuna_seed(seed)}


class TPEOptimizer(Optimizer):
    """Optuna's multivariate TPE over the stiffness box, a bout per generation (module docs)."""

    name: ClassVar[str] = "tpe"

    def __init__(self, settings: OptimizerSettings, seed: int) -> None:
        """A fresh optimiser at generation 0; ``seed`` fixes every random draw."""
        self._settings = settings
        self._seed = _box.check_seed(seed)
        self._sampler_settings = _sampler_settings(settings, self._seed)
        with _quiet():
            sampler = optuna.samplers.TPESampler(**self._sampler_settings)
            self._study = optuna.create_study(storage=optuna.storages.InMemoryStorage(),
                                              sampler=sampler, study_name=_STUDY_NAME,
                                              direction="minimize")
        self._generation = 0
        self._pending: tuple[Candidate, ...] | None = None
        self._pending_numbers: list[int] | None = None
        self._last_points: np.ndarray | None = None

    def _names(self) -> list[str]:
        return [f"x{j}" for j in range(self._settings.dimension)]

    def _distributions(self) -> dict[str, BaseDistribution]:
        s = self._settings
        return {name: FloatDistribution(lo, hi)
                for name, lo, hi in zip(self._names(), s.lower, s.upper, strict=True)}

    # -- the ask/tell cycle -----------------------------------------------------------
    def ask(self) -> list[Candidate]:
        """The next generation's ``popsize`` trials (the same ones until :meth:`tell`)."""
        if self._pending is None:
            distributions, names = self._distributions(), self._names()
            lower, upper = np.array(self._settings.lower), np.array(self._settings.upper)
            g = self._generation + 1
            candidates, numbers = [], []
            with _quiet():
                for k in range(self._settings.popsize):
                    trial = self._study.ask(fixed_distributions=distributions)
                    x = tuple(float(trial.params[name]) for name in names)
                    if not (np.all(np.isfinite(x)) and np.all(lower <= x)
                            and np.all(np.asarray(x) <= upper)):
                        raise RuntimeError(f"Optuna sampled {x}, outside the bounds")
                    candidates.append(Candidate(generation=g, index=k, sampled=x, applied=x))
                    numbers.append(trial.number)
            self._pending = tuple(candidates)
            self._pending_numbers = numbers
        return list(self._pending)

    def tell(self, costs: Sequence[float]) -> None:
        """Complete the pending generation; ValueError if none is pending or costs are bad."""
        if self._pending is None or self._pending_numbers is None:
            raise ValueError(f"no pending generation to tell (generation {self._generation} "
                             "was the last told): call ask() first")
        values = _box.check_costs(costs, len(self._pending))
        with _quiet():
            for number, value in zip(self._pending_numbers, values, strict=True):
                self._study.tell(number, float(value))
        self._last_points = np.array([c.applied for c in self._pending], dtype=float)
        self._generation += 1
        self._pending = None
        self._pending_numbers = None

    # -- state --------------------------------------------------------------------
    @property
    def seed(self) -> int:
        """The optimiser's seed (Optuna's samplers get :func:`optuna_seed` of it)."""
        return self._seed

    @property
    def study(self) -> optuna.Study:
        """The Optuna study (read it, do not ask or tell it directly)."""
        return self._study

    @property
    def generation(self) -> int:
        """Number of generations told so far."""
        return self._generation

    @property
    def pending(self) -> bool:
        """True between :meth:`ask` and :meth:`tell`."""
        return self._pending is not None

    @property
    def mean(self) -> np.ndarray:
        """``study.best_params`` (best observed trial), ``mean0`` before the first tell."""
        if self._generation == 0:
            return np.array(self._settings.mean0, dtype=float)
        with _quiet():
            best = self._study.best_params
        return np.array([best[name] for name in self._names()], dtype=float)

    @property
    def covariance(self) -> np.ndarray:
        """Spread of the last told generation's applied points (module docs), n×n."""
        if self._last_points is None:
            width = np.array(self._settings.upper) - np.array(self._settings.lower)
            return np.diag(width ** 2 / 12.0)
        return np.atleast_2d(np.cov(self._last_points, rowvar=False, ddof=1))

    @property
    def sigma(self) -> float:
        """``sqrt(mean(diag(covariance)))``: one overall spread, in Nm/rad."""
        return float(np.sqrt(np.mean(np.diag(self.covariance))))

    def status(self) -> dict[str, float | str]:
        """What proposes the next bout (random start or TPE) and the best cost observed."""
        complete = self._generation * self._settings.popsize
        out: dict[str, float | str] = {
            "model": "tpe" if complete >= self._settings.startup_trials else "random (startup)"}
        if self._generation:
            with _quiet():
                out["best_cost"] = float(self._study.best_value)
        return out

    def learning_rates(self) -> dict[str, float | list[float]]:
        """The TPE sampler's settings (TPE has no learning rates)."""
        return dict(self._sampler_settings)

    # -- persistence ----------------------------------------------------------------
    def save(self) -> bytes:
        """The whole state (study with its storage and sampler, pending trials)."""
        payload = {
            "settings": asdict(self._settings),
            "seed": self._seed,
            "optuna_version": OPTUNA_VERSION,
            "generation": self._generation,
            "study": self._study,
            "pending": pending_to_state(self._pending),
            "pending_numbers": self._pending_numbers,
            "last_points": self._last_points,
        }
        with _quiet():
            data = pickle.dumps(payload, protocol=_PICKLE_PROTOCOL)
        return pack_snapshot(self.name, data)

    @classmethod
    def _restore(cls, payload: bytes) -> TPEOptimizer:
        try:
            with _quiet():
                state = pickle.loads(payload)
            settings = OptimizerSettings(**state["settings"])
            study = state["study"]
            if not isinstance(study, optuna.Study):
                raise TypeError(f"expected an Optuna study, got {type(study).__name__}")
            generation = int(state["generation"])
            seed = int(state["seed"])
            pending = state["pending"]
            numbers = state["pending_numbers"]
            last_points = state["last_points"]
        except Exception as exc:  # any unreadable payload is one clear error
            raise ValueError(f"damaged tpe optimiser snapshot ({exc})") from exc
        if state.get("optuna_version") != OPTUNA_VERSION:
            log.warning("optimiser snapshot was written with Optuna %s, running %s: the "
                        "continuation may differ", state.get("optuna_version"), OPTUNA_VERSION)
        self = cls.__new__(cls)
        self._settings = settings
        self._seed = seed
        self._sampler_settings = _sampler_settings(settings, seed)
        self._study = study
        self._generation = generation
        self._pending = pending_from_state(pending)
        self._pending_numbers = None if numbers is None else [int(n) for n in numbers]
        self._last_points = last_points
        return self
