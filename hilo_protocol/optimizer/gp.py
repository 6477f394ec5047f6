"""A small Gaussian-process surrogate of the cost, for recommending a stiffness.

Pure numpy, no randomness. The model of the cost ``J`` of trial ``t`` at stiffness
``k_t`` in bout (generation) ``b_t`` is::

    log J_t = c + f(k_t) + u(b_t) + ε_t
    f ~ GP(0, s² · Matérn-5/2(‖(z − z') / ℓ‖)),   u(b) ~ N(0, s²·τ),   ε ~ N(0, s²·ρ)

on warped stiffness ``z = √((k − lower) / (upper − lower))`` per joint, with one length
scale per joint (ℓ_hip, ℓ_knee). The square root is the controller's own geometry —
its damping is ``c_cr·√K`` — and it spreads out the low stiffnesses, where the cost
changes steeply (a joint with no stiffness is a cliff), against the flat high ones.
``u`` is a bout effect: every bout is walked after a
break, in its own state of learning, fatigue and rest, so trials of a bout share an
offset that says nothing about stiffness (the drift of a human participant). The log
makes the model multiplicative: a noisy trial far up a steep side of the landscape does
not dominate the fit. The constant ``c`` is estimated by generalised least squares,
``s²`` in closed form, and ``(ℓ, ρ, τ)`` by maximum likelihood over a fixed grid
(:data:`LENGTHSCALES`, :data:`NOISE_RATIOS`, :data:`BOUT_RATIOS`) — deterministic and
cheap (a 70 × 70 Cholesky per grid point, ~0.2 s a fit).

:func:`recommend` returns the point of a grid over the box where the posterior of
``f`` is lowest after a support penalty: ``μ + κ·r``, with ``μ`` the posterior mean of
the log cost, ``r`` ∈ [0, 1] the posterior sd of ``f`` over its prior sd, and ``κ`` =
:data:`DEFAULT_KAPPA` (a point nobody walked near pays up to ``κ`` in log cost).
Between two points predicted about as good, the one the trials support better wins,
so the recommendation does not chase a single lucky trial or extrapolate into a corner.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["BOUT_RATIOS", "DEFAULT_KAPPA", "LENGTHSCALES", "NOISE_RATIOS", "SurrogateFit",
           "fit_surrogate", "recommend", "warp"]

#: Candidate length scales ℓ of the Matérn kernel per joint, in warped units (0 … 1).
LENGTHSCALES: tuple[float, ...] = (0.08, 0.12, 0.18, 0.27, 0.4, 0.6)
#: Candidate trial-noise variances ρ, relative to the signal variance s².
NOISE_RATIOS: tuple[float, ...] = (0.03, 0.1, 0.3, 1.0, 3.0)
#: Candidate bout-effect variances τ, relative to s².
BOUT_RATIOS: tuple[float, ...] = (0.0, 0.1, 0.3, 1.0)
#: Weight κ of the posterior standard deviation in the recommendation's bound.
DEFAULT_KAPPA = 1.0
#: Points per axis of the recommendation grid over the box.
GRID_POINTS = 41


def _matern52(d: np.ndarray) -> np.ndarray:
    s = math.sqrt(5.0) * d
    return (1.0 + s + s * s / 3.0) * np.exp(-s)


def _differences(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-joint differences ``(len(a), len(b), d)``."""
    return a[:, None, :] - b[None, :, :]


def _distances(diff: np.ndarray, lengthscales: tuple[float, ...]) -> np.ndarray:
    return np.sqrt(np.sum((diff / np.asarray(lengthscales)) ** 2, axis=-1))


def warp(stiffness: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The model's input coordinates: ``√`` of the stiffness scaled to [0, 1] per joint."""
    x = (np.asarray(stiffness, dtype=float) - lower) / (upper - lower)
    return np.sqrt(np.clip(x, 0.0, 1.0))


@dataclass(frozen=True)
class SurrogateFit:
    """A fitted surrogate: hyperparameters and what prediction needs."""

    lower: np.ndarray  # box, Nm/rad
    upper: np.ndarray
    points: np.ndarray  # (n, d) warped stiffnesses (:func:`warp`)
    alpha: np.ndarray  # K⁻¹ (y − c)
    cholesky: np.ndarray  # L with L·Lᵀ = K (the kernel matrix over s²)
    lengthscale: tuple[float, ...]  # one per joint, in warped units
    noise_ratio: float
    bout_ratio: float
    signal_variance: float
    constant: float
    log_likelihood: float

    def predict(self, stiffness: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean of ``c + f`` (log cost) and sd of ``f`` over its prior sd ``s``.

        ``stiffness`` is ``(m, d)`` in Nm/rad; the second array lies in [0, 1]: 0 where
        the trials pin ``f`` down, 1 where they say nothing about it.
        """
        z = warp(stiffness, self.lower, self.upper)
        kx = _matern52(_distances(_differences(z, self.points), self.lengthscale))
        mean = self.constant + kx @ self.alpha
        v = np.linalg.solve(self.cholesky, kx.T)
        return mean, np.sqrt(np.clip(1.0 - np.sum(v * v, axis=0), 0.0, 1.0))


def fit_surrogate(stiffness: np.ndarray, cost: np.ndarray, bout: np.ndarray,
                  lower: np.ndarray, upper: np.ndarray) -> SurrogateFit:
    """Fit the model of the module docs to trials ``(stiffness (n, d), cost (n,), bout (n,))``.

    Costs must be positive (Eq. 1 is). Raises ValueError for fewer than 3 trials.
    """
    x = np.asarray(stiffness, dtype=float)
    j = np.asarray(cost, dtype=float)
    b = np.asarray(bout)
    lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    if len(j) < 3 or x.shape != (len(j), len(lo)) or b.shape != j.shape:
        raise ValueError("the surrogate needs ≥ 3 trials with matching stiffness, cost, bout")
    if not np.all(j > 0):
        raise ValueError("the surrogate models log cost: every cost must be > 0")
    y = np.log(j)
    n = len(y)
    z = warp(x, lo, hi)
    diff = _differences(z, z)
    same_bout = (b[:, None] == b[None, :]).astype(float)
    ones = np.ones(n)
    best: SurrogateFit | None = None
    for ell in itertools.product(LENGTHSCALES, repeat=len(lo)):
        kf = _matern52(_distances(diff, ell))
        for rho in NOISE_RATIOS:
            for tau in BOUT_RATIOS:
                k = kf + rho * np.eye(n) + tau * same_bout
                chol = np.linalg.cholesky(k)
                k_ones = _solve(chol, ones)
                c = float(k_ones @ y / (ones @ k_ones))
                alpha = _solve(chol, y - c)
                s2 = max(float((y - c) @ alpha) / n, 1e-12)
                ll = -0.5 * n * math.log(s2) - float(np.sum(np.log(np.diag(chol))))
                if best is None or ll > best.log_likelihood + 1e-12:
                    best = SurrogateFit(lower=lo, upper=hi, points=z, alpha=alpha,
                                        cholesky=chol, lengthscale=tuple(ell),
                                        noise_ratio=rho, bout_ratio=tau, signal_variance=s2,
                                        constant=c, log_likelihood=ll)
    assert best is not None
    return best


def _solve(chol: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    return np.linalg.solve(chol.T, np.linalg.solve(chol, rhs))


def recommend(fit: SurrogateFit, kappa: float = DEFAULT_KAPPA,
              grid_points: int = GRID_POINTS) -> tuple[np.ndarray, float, float]:
    """The grid point minimising ``μ + κ·r`` (module docs): ``(stiffness, cost, r)``.

    ``cost`` is the predicted cost ``exp(μ)`` there (bout effect excluded), ``r`` its
    relative posterior sd (0: pinned down by the trials, 1: unknown).
    """
    axes = [np.linspace(lo, hi, grid_points) for lo, hi in zip(fit.lower, fit.upper,
                                                               strict=True)]
    grid = np.stack([a.ravel() for a in np.meshgrid(*axes, indexing="ij")], axis=1)
    mean, r = fit.predict(grid)
    i = int(np.argmin(mean + kappa * r))
    return grid[i], float(np.exp(mean[i])), float(r[i])
