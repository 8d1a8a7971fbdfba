"""Resampling schemes of the particle filter, as plain functions found by name.

Each scheme has the signature ``indices = scheme(weights, n, rng)``: ``weights (N,)``
normalised (non-negative, summing to 1), ``n`` the number of offspring, ``rng`` an explicit
``numpy.random.Generator``; it returns ``indices (n,)`` into ``0 .. N-1`` whose expected
counts are ``n * weights`` (unbiased). Cumulative sums are computed with a walk that
stops at the last particle (as if the last cumulative weight were 1), so floating-point
round-off can never index out of range. :func:`resample` validates its input and dispatches by name.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskmpc.agents.estimation import kernels


def invert_cdf(weights: NDArray[np.float64], positions: NDArray[np.float64]) -> NDArray[np.intp]:
    """Particle index ``(n,)`` of each sorted position ``(n,)`` in ``[0, 1)`` (see
    :func:`.kernels.invert_cdf`)."""
    return _invert(weights, positions, 1, 0.0, positions.shape[0])


def _invert(weights, offsets, step: int, spacing: float, n: int) -> NDArray[np.intp]:
    out = np.empty(n, dtype=np.intp)
    kernels.invert_cdf(weights, offsets, step, spacing, out)
    return out

Scheme = Callable[[NDArray[np.float64], int, np.random.Generator], NDArray[np.intp]]


def systematic(weights: NDArray[np.float64], n: int, rng: np.random.Generator) -> NDArray[np.intp]:
    """One uniform offset shared by ``n`` evenly spaced positions (lowest variance; default)."""
    return _invert(weights, np.array([rng.random() / n]), 0, 1.0 / n, n)


def stratified(weights: NDArray[np.float64], n: int, rng: np.random.Generator) -> NDArray[np.intp]:
    """One independent uniform position in each of ``n`` equal strata of ``[0, 1)``."""
    return _invert(weights, rng.random(n) / n, 1, 1.0 / n, n)


def multinomial(weights: NDArray[np.float64], n: int, rng: np.random.Generator) -> NDArray[np.intp]:
    """``n`` independent draws from the categorical distribution ``weights`` (in sorted
    order: the sorted uniforms are inverted in one walk)."""
    return invert_cdf(weights, np.sort(rng.random(n)))


def residual(weights: NDArray[np.float64], n: int, rng: np.random.Generator) -> NDArray[np.intp]:
    """``floor(n w_i)`` copies of particle i, the remaining offspring drawn multinomially."""
    scaled = n * weights
    counts = np.floor(scaled).astype(np.intp)
    rest = n - int(counts.sum())
    deterministic = np.repeat(np.arange(weights.shape[0]), counts)
    if rest <= 0:
        return deterministic[:n]
    leftover = scaled - counts
    return np.concatenate([deterministic, multinomial(leftover / leftover.sum(), rest, rng)])


RESAMPLING_SCHEMES: dict[str, Scheme] = {
    "systematic": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
    "residual": residual,
}


def get_scheme(name: str) -> Scheme:
    """The resampling function called ``name`` (a key of :data:`RESAMPLING_SCHEMES`)."""
    try:
        return RESAMPLING_SCHEMES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown resampling scheme {name!r}; "
                         f"choose one of {sorted(RESAMPLING_SCHEMES)}") from None


def resample(weights: ArrayLike, n: int, rng: np.random.Generator,
             scheme: str = "systematic") -> NDArray[np.intp]:
    """Offspring indices ``(n,)`` drawn from ``weights (N,)`` by the named scheme.

    ``weights`` must be finite and non-negative with a positive sum; they are normalised
    here. ``rng`` must be a ``numpy.random.Generator`` (no global RNG).
    """
    func = get_scheme(scheme)
    w = np.asarray(weights, dtype=float)
    if w.ndim != 1 or w.shape[0] == 0:
        raise ValueError(f"weights must have shape (N,) with N >= 1, got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("weights must be finite and >= 0; normalise log-weights with "
                         "a log-sum-exp before resampling")
    total = w.sum()
    if not total > 0:
        raise ValueError("weights sum to 0: at least one particle needs positive weight")
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError("rng must be a numpy.random.Generator, e.g. np.random.default_rng(seed)")
    return func(w / total, int(n), rng)
