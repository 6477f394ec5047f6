"""Everything that touches pycma: quiet import, private RNG, tutorial parameters, options.

Kept apart from :mod:`hilo_protocol.optimizer.cmaes` so that the pycma-specific knowledge
(which option changes which learning rate, which internals need care after unpickling)
lives in one place.
"""

from __future__ import annotations

import math
import sys
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

# pycma imports matplotlib.pyplot (plotting) and scipy.stats (an optional Kendall tau)
# at import time: ~0.7 s of every CLI start, for nothing the optimiser uses. Both are
# hidden while cma is imported (pycma has its own fallbacks) and visible again after,
# for modules not yet imported; if the process already has them, nothing changes.
# (matplotlib itself too: hiding only its pyplot still imports the package, ~0.2 s).
_HIDDEN = [name for name in ("matplotlib", "matplotlib.pyplot", "scipy.stats")
           if name not in sys.modules]
with warnings.catch_warnings():
    # pycma warns at import time when matplotlib is missing (plotting only); under
    # "warnings as errors" that would make the import itself fail.
    warnings.simplefilter("ignore")
    for _name in _HIDDEN:
        sys.modules[_name] = None  # type: ignore[assignment]
    try:
        import cma
        from cma.sigma_adaptation import CMAAdaptSigmaCSA
        from cma.utilities.math import Mh
        from cma.utilities.utils import SolutionDict
    finally:
        for _name in _HIDDEN:
            if sys.modules.get(_name, 0) is None:
                del sys.modules[_name]

CMA_VERSION: str = cma.__version__
CMAEvolutionStrategy = cma.CMAEvolutionStrategy


class GeneratorRandn:
    """pycma's ``randn`` option backed by our own seeded :class:`numpy.random.Generator`.

    pycma calls ``randn(rows, n)``; by default that is ``np.random.randn``, i.e. numpy's
    global state, which anything else in the process may advance. This small picklable
    class keeps the stream private, so the same seed gives the same candidates.
    """

    def __init__(self, seed: int) -> None:
        self.generator = np.random.Generator(np.random.PCG64(seed))

    def __call__(self, *shape: int) -> np.ndarray:
        """Standard normal draws of the given shape."""
        return self.generator.standard_normal(size=shape)


@dataclass(frozen=True)
class TutorialParameters:
    """Default strategy parameters of Hansen's tutorial (arXiv:1604.00772), Table 1."""

    weights: tuple[float, ...]  # μ positive recombination weights, summing to 1
    mueff: float
    c1: float
    cmu: float
    cc: float
    cs: float
    damps: float

    @classmethod
    def compute(cls, n: int, popsize: int) -> TutorialParameters:
        """Parameters for dimension ``n`` and population size ``popsize`` (λ).

        Weights are ``w'_i = ln(μ + 1/2) − ln i`` for ``i = 1..μ``, ``μ = ⌊λ/2⌋``: the
        form that reproduces the paper's Table I for λ = 7 (μ_eff ≈ 2.029,
        c_μ ≈ 0.058). It equals the 2016 tutorial's ``ln((λ+1)/2) − ln i`` for even λ.
        """
        mu = popsize // 2
        raw = [math.log(mu + 0.5) - math.log(i) for i in range(1, mu + 1)]
        total = sum(raw)
        weights = tuple(w / total for w in raw)
        mueff = 1.0 / sum(w * w for w in weights)
        c1 = 2.0 / ((n + 1.3) ** 2 + mueff)
        cmu = min(1.0 - c1, 2.0 * (mueff - 2.0 + 1.0 / mueff) / ((n + 2) ** 2 + mueff))
        cc = (4.0 + mueff / n) / (n + 4.0 + 2.0 * mueff / n)
        cs = (mueff + 2.0) / (n + mueff + 5.0)
        damps = 1.0 + 2.0 * max(0.0, math.sqrt((mueff - 1.0) / (n + 1.0)) - 1.0) + cs
        return cls(weights, mueff, c1, cmu, cc, cs, damps)


class TutorialCSA(CMAAdaptSigmaCSA):
    """pycma's cumulative step-size adaptation with the tutorial's c_σ, d_σ and h_σ.

    pycma computes ``cs = min(1/2, (μeff+2)/(n+μeff+3))`` and its own damping; the
    tutorial (and the paper) use ``cσ = (μeff+2)/(n+μeff+5)`` and
    ``dσ = 1 + 2 max(0, √((μeff−1)/(n+1)) − 1) + cσ``. The stall indicator h_σ is the
    tutorial's ``‖pσ‖/√(1−(1−cσ)^{2(g+1)}) < (1.4 + 2/(n+1)) E‖N(0,I)‖``.
    The σ update itself is pycma's (the tutorial's formula, with E‖N(0,I)‖ evaluated
    accurately rather than by its series approximation).
    """

    def compute_cs(self, N: int, mueff: float) -> float:  # noqa: N803 (pycma's signature)
        """Tutorial c_σ."""
        return (mueff + 2.0) / (N + mueff + 5.0)

    def compute_damps(self, N: int, mueff: float, popsize: int | None = None,  # noqa: N803
                      lam_mirr: int | None = None, damp_fac: float | None = None) -> float:
        """Tutorial d_σ (pycma multiplies it by its ``CSA_dampfac`` option, here 1)."""
        factor = 1.0 if damp_fac is None else damp_fac
        return factor * (1.0 + 2.0 * max(0.0, math.sqrt((mueff - 1.0) / (N + 1.0)) - 1.0)
                         + self.cs)

    def hsig(self, es: Any) -> bool:
        """Tutorial h_σ; ``es.countiter`` is g+1 while pycma's ``tell`` runs."""
        self._update_ps(es)
        n = es.N
        norm = float(np.sqrt(np.sum(self.ps ** 2)))
        norm /= math.sqrt(1.0 - (1.0 - self.cs) ** (2 * es.countiter))
        return norm < (1.4 + 2.0 / (n + 1.0)) * Mh.chiN(n)


def _common_options(popsize: int, c_mean: float, seed: int) -> dict[str, Any]:
    return {
        "popsize": popsize,
        "CMA_cmean": c_mean,
        "randn": GeneratorRandn(seed),
        "seed": np.nan,  # "do nothing": never touch numpy's global random state
        "verbose": -9,
        "verb_disp": 0,
        "verb_log": 0,
        "verb_time": False,
        "signals_filename": "",  # never read options from a file in the working folder
    }


def paper_options(n: int, popsize: int, c_mean: float, seed: int) -> dict[str, Any]:
    """pycma options whose *effective* parameters equal the tutorial's (paper's) values."""
    tp = TutorialParameters.compute(n, popsize)
    # pycma's model sampler computes c1 = min(1, λ/6)·2/((n+1.3)²+μeff) and
    # cμ = min(1−c1, 2(0.25+μeff−2+1/μeff)/((n+2)²+μeff)) and multiplies them by
    # CMA_rankone and CMA_rankmu in the update: scale them onto the tutorial's values.
    pycma_c1 = min(1.0, popsize / 6.0) * 2.0 / ((n + 1.3) ** 2 + tp.mueff)
    pycma_cmu = min(1.0 - pycma_c1, 2.0 * (0.25 + tp.mueff - 2.0 + 1.0 / tp.mueff)
                    / ((n + 2) ** 2 + tp.mueff))
    options = _common_options(popsize, c_mean, seed)
    options.update({
        # λ weights: μ positive, the rest zero (no negative weights, no active CMA)
        "CMA_recombination_weights": list(tp.weights) + [0.0] * (popsize - len(tp.weights)),
        "CMA_active": False,
        "CMA_rankone": tp.c1 / pycma_c1,
        "CMA_rankmu": tp.cmu / pycma_cmu,
        "CMA_mirrors": 0,  # pycma mirrors samples when λ < 6; the tutorial never does
        "AdaptSigma": TutorialCSA,  # tutorial c_σ, d_σ and h_σ
        "CSA_dampfac": 1.0,
    })
    return options


def pycma_options(popsize: int, c_mean: float, seed: int) -> dict[str, Any]:
    """pycma's own defaults (active CMA with negative weights included)."""
    return _common_options(popsize, c_mean, seed)


def effective_parameters(es: Any) -> dict[str, float | list[float]]:
    """The learning rates pycma actually uses in ``tell`` (not just its ``sp`` record)."""
    sp, opts = es.sp, es.opts
    model = es.sm.parameters(mueff=sp.weights.mueff, lam=sp.weights.lambda_)
    on = float(opts["CMA_on"])
    return {
        "weights": [float(w) for w in sp.weights.positive_weights],
        "mueff": float(sp.weights.mueff),
        "c1": on * float(opts["CMA_rankone"]) * float(model["c1"]),
        "cmu": on * float(opts["CMA_rankmu"]) * float(model["cmu"]),
        "cc": float(sp.cc),
        "cs": float(es.adapt_sigma.cs),
        "damps": float(es.adapt_sigma.damps) * float(opts["CSA_dampfac"]),
        "c_mean": float(sp.cmean),
    }


def _rehash(archive: SolutionDict) -> None:
    """Recompute the keys of a pycma solution archive after unpickling.

    pycma keys its archives by ``hash(x.tobytes())``, and bytes hashes differ between
    Python processes (PYTHONHASHSEED), so an archive unpickled in a new process would
    no longer find the solutions it holds (e.g. mirrored samples, sent solutions).
    """
    remap = {key: (x if isinstance(x, int) else archive.key(x))
             for key, x in archive._unhashed_keys.items()}
    archive.data = {remap.get(k, k): v for k, v in archive.data.items()}
    archive.data_with_same_key = {remap.get(k, k): v
                                  for k, v in archive.data_with_same_key.items()}
    archive._unhashed_keys = {remap.get(k, k): x for k, x in archive._unhashed_keys.items()}


def rehash_archives(es: Any) -> None:
    """Rehash every pycma solution archive held by ``es`` (one level of nesting deep)."""
    for value in list(vars(es).values()):
        if isinstance(value, SolutionDict):
            _rehash(value)
        elif hasattr(value, "__dict__") and not isinstance(value, type):
            for inner in vars(value).values():
                if isinstance(inner, SolutionDict):
                    _rehash(inner)
