"""Compiled hot path of a particle-filter update (numba; one core, no threads).

- :func:`jitter_and_residuals`: the Liu-West jitter move of every particle, reflected into
  the prior box, then ``d2_i = ||x_k - f(x_{k-1}, u_{k-1}, theta_i)||^2 / sigma_w^2``.
  ``f`` is the very source of :func:`riskmpc.envs.dynamics._rk4_components` compiled by
  numba (its ``_accelerations`` bound to the compiled
  :func:`riskmpc.envs.dynamics._accelerations`): no second copy of the dynamics; tests
  check it equals ``model.step``.
- :func:`copies`: which resampled particles duplicate an earlier one.
- :func:`normalise`: tempered log-weights, their log-sum-exp normalisation and the ESS.
- :func:`eti_box`: the equal-tail credible box; :func:`invert_cdf`: resampling's lookup.
"""

from __future__ import annotations

import math
import types

import numba
import numpy as np
from numpy.typing import NDArray

from riskmpc.envs import dynamics
from riskmpc.envs.model import CartPoleModel

_JIT = {"cache": True, "error_model": "numpy"}
_accelerations = numba.njit(cache=True, inline="always")(dynamics._accelerations)
_rk4_components = numba.njit(cache=True, inline="always")(types.FunctionType(
    dynamics._rk4_components.__code__,
    {**vars(dynamics), "_accelerations": _accelerations},
    "_rk4_components"))
D2_CAP = 1e300  # a non-finite or larger residual counts as this (finite) value


@numba.njit(cache=True, inline="always")
def _sin(a: float) -> float:
    return math.sin(a)


@numba.njit(cache=True, inline="always")
def _cos(a: float) -> float:
    return math.cos(a)


@numba.njit(**_JIT)
def _reflect(v: float, lo: float, hi: float) -> float:
    if v < lo:
        v = 2.0 * lo - v
    if v > hi:
        v = 2.0 * hi - v
    return min(max(v, lo), hi)


@numba.njit(**_JIT)
def _move_and_residuals(particles, weights, copies, z, shrink, floor_var, low, high, x0, x1, x2,
                        x3, u, y0, y1, y2, y3, dt, cart_mass, gravity, inv_var, moved, d2):
    n = particles.shape[0]
    mean0 = mean1 = 0.0
    for i in range(n):
        mean0 += weights[i] * particles[i, 0]
        mean1 += weights[i] * particles[i, 1]
    s00 = s01 = s11 = 0.0
    for i in range(n):
        c0 = particles[i, 0] - mean0
        c1 = particles[i, 1] - mean1
        s00 += weights[i] * c0 * c0
        s01 += weights[i] * c0 * c1
        s11 += weights[i] * c1 * c1
    h2 = 1.0 - shrink * shrink  # jitter covariance h2 * cov + diag(floor_var), Cholesky:
    k00 = math.sqrt(h2 * s00 + floor_var[0])
    k10 = h2 * s01 / k00
    k11 = math.sqrt(max(h2 * s11 + floor_var[1] - k10 * k10, 0.0))
    f0, f1 = math.sqrt(floor_var[0]), math.sqrt(floor_var[1])
    for i in range(n):
        if copies[i]:
            m = mean0 + shrink * (particles[i, 0] - mean0) + k00 * z[i, 0]
            l = mean1 + shrink * (particles[i, 1] - mean1) + k10 * z[i, 0] + k11 * z[i, 1]
        else:
            m = particles[i, 0] + f0 * z[i, 0]
            l = particles[i, 1] + f1 * z[i, 1]
        m = _reflect(m, low[0], high[0])
        l = _reflect(l, low[1], high[1])
        moved[i, 0] = m
        moved[i, 1] = l
        p, pd, q, qd = _rk4_components(x0, x1, x2, x3, u, m, l, dt, cart_mass, gravity,
                                       _sin, _cos)
        r = ((y0 - p) ** 2 + (y1 - pd) ** 2 + (y2 - q) ** 2 + (y3 - qd) ** 2) * inv_var
        d2[i] = r if r <= D2_CAP else D2_CAP  # also catches NaN


def jitter_and_residuals(model: CartPoleModel, particles: NDArray[np.float64],
                         weights: NDArray[np.float64], copies: NDArray[np.bool_],
                         z: NDArray[np.float64], shrink: float,
                         floor: NDArray[np.float64], x_prev: NDArray[np.float64], u: float,
                         x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Jittered particles and their squared Mahalanobis transition residuals.

    With the weighted cloud's mean ``mu`` and covariance ``S``, a particle that is a copy
    made by the last resampling moves by ``theta_i^- = mu + a (theta_i - mu) + K z_i``,
    ``K K^T = (1 - a^2) S + diag(floor^2)`` (Liu-West move plus an isotropic floor), every
    other one by ``theta_i^- = theta_i + floor * z_i``; moves are reflected at and clipped
    into the prior box. Then ``d2_i = ||x - f(x_prev, u, theta_i^-)||^2 / sigma_w^2`` (capped at :data:`D2_CAP`).

    Args:
        particles: ``(N, 2)`` [kg, m]; weights: ``(N,)`` normalised; copies: ``(N,)``
            bool, which particles are copies (see :func:`copies`); z: ``(N, 2)``
            standard normal draws; shrink: Liu-West ``a``; floor: ``(2,)`` [kg, m].
        x_prev, x: ``(4,)`` [m, m/s, rad, rad/s]; u: force [N].

    Returns:
        ``(moved (N, 2), d2 (N,))``.
    """
    n = particles.shape[0]
    moved, d2 = np.empty((n, 2)), np.empty(n)
    _move_and_residuals(particles, weights, copies, z, shrink, floor * floor, model.prior_low,
                        model.prior_high, *x_prev.tolist(), u, *x.tolist(), model.dt,
                        model.cart_mass, model.gravity, 1.0 / model.noise_std ** 2, moved, d2)
    return moved, d2


@numba.njit(**_JIT)
def log_evidence(log_w, d2, log_norm):
    """``log sum_i w_i N(x; f_i, sigma^2 I)`` with ``log N = log_norm - d2 / 2``."""
    top = -np.inf
    for i in range(d2.shape[0]):
        top = max(top, log_w[i] - 0.5 * d2[i])
    acc = 0.0
    for i in range(d2.shape[0]):
        acc += math.exp(log_w[i] - 0.5 * d2[i] - top)
    return log_norm + top + math.log(acc)


@numba.njit(**_JIT)
def normalise(log_w, d2, beta, out_log_w, out_w):
    """``log w_i' = log w_i - beta d2_i / 2`` normalised (log-sum-exp); returns the ESS."""
    top = -np.inf
    for i in range(d2.shape[0]):
        out_log_w[i] = log_w[i] - 0.5 * beta * d2[i]
        top = max(top, out_log_w[i])
    acc = 0.0
    for i in range(d2.shape[0]):
        out_w[i] = math.exp(out_log_w[i] - top)
        acc += out_w[i]
    log_acc = math.log(acc)
    sq = 0.0
    for i in range(d2.shape[0]):
        out_log_w[i] -= top + log_acc
        out_w[i] /= acc
        sq += out_w[i] * out_w[i]
    return 1.0 / sq


@numba.njit(**_JIT)
def eti_box(particles, weights, level):
    """Equal-tail box ``(low (2,), high (2,))`` with joint mass ``>= level``.

    The depth of a particle on an axis is the smaller of the mass at-or-below and the
    mass at-or-above it; a particle is kept at trimming ``tau`` iff its depth exceeds
    ``tau`` on both axes. Sorting by the smaller depth gives the largest ``tau`` whose kept
    set has mass ``>= level``; the box is the bounding box of the kept particles.
    """
    n = particles.shape[0]
    depth = np.full(n, np.inf)
    for d in range(2):
        order = np.argsort(particles[:, d])
        cdf = 0.0
        for r in range(n):
            i = order[r]
            above = 1.0 - cdf
            cdf += weights[i]
            depth[i] = min(depth[i], min(cdf, above))
    order = np.argsort(-depth)
    acc = 0.0
    cut = depth[order[n - 1]]
    for r in range(n):
        acc += weights[order[r]]
        if acc >= level - 1e-12:
            cut = depth[order[r]]
            break
    low = np.full(2, np.inf)
    high = np.full(2, -np.inf)
    for i in range(n):
        if depth[i] >= cut:
            for d in range(2):
                low[d] = min(low[d], particles[i, d])
                high[d] = max(high[d], particles[i, d])
    return low, high


@numba.njit(**_JIT)
def invert_cdf(weights, positions):
    """Index ``i`` with ``cdf[i-1] <= position < cdf[i]`` per position in ``[0, 1)``; the
    last cdf value is forced to 1 and indices clipped to ``N - 1`` (round-off safe)."""
    cdf = np.cumsum(weights)
    cdf[-1] = 1.0
    idx = np.searchsorted(cdf, positions, side="right")
    return np.minimum(idx, weights.shape[0] - 1)


@numba.njit(**_JIT)
def copies(indices, n):
    """``(len(indices),)`` bool: True where ``indices[j]`` already occurred before ``j``
    (the offspring beyond the first of each resampled particle)."""
    seen = np.zeros(n, dtype=np.bool_)
    out = np.empty(indices.shape[0], dtype=np.bool_)
    for j in range(indices.shape[0]):
        out[j] = seen[indices[j]]
        seen[indices[j]] = True
    return out
