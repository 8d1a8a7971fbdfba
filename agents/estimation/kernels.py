"""Compiled hot path of a particle-filter update (numba; one core, no threads).

- :func:`jitter_and_residuals`: the Liu-West jitter move of every particle, reflected into
  the prior box, then ``d2_i = ||x_k - f(x_{k-1}, u_{k-1}, theta_i)||^2 / sigma_w^2``.
  ``f`` is the very source of :func:`riskmpc.envs.dynamics.rk4_components` compiled by
  numba (given the compiled :func:`riskmpc.envs.dynamics.accelerations` and the
  polynomial sin / cos of :mod:`riskmpc.trig`): no second copy of the dynamics; tests
  check it equals ``model.step``.
- :func:`normalise`: tempered log-weights, their log-sum-exp normalisation and the ESS.
- :func:`gather`: the resampled cloud and which of its particles are copies.
- :func:`cloud_mass`: validation of a weighted cloud in one pass.
- :func:`eti_box`: the equal-tail credible box; :func:`invert_cdf`: resampling's lookup.

The polynomial sin / cos and contiguous particle columns let the residual loop vectorise;
the bucket-sorted tails spare :func:`eti_box` a full sort (``benchmarks/bench_filter.py``
times both; docs/performance.md).
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from riskmpc import trig
from riskmpc.envs import dynamics
from riskmpc.envs.model import CartPoleModel
from riskmpc.jit import jit

_accelerations = jit(inline=True)(dynamics.accelerations)
_rk4_components = jit(inline=True)(dynamics.rk4_components)
D2_CAP = 1e300  # a non-finite or larger residual counts as this (finite) value
_Scalar = TypeVar("_Scalar", bound=np.generic)


def readonly(a: NDArray[_Scalar]) -> NDArray[_Scalar]:
    """A read-only view of ``a``, for a kernel argument the kernel only reads.

    numba types the writeable flag, so a kernel called with read-only and writeable
    arrays is compiled once for each combination (the filter's own arrays are read-only,
    those an update makes writeable): one more compile per extra signature."""
    view = a.view()
    view.flags.writeable = False
    return view


@jit
def _reflect(v: float, lo: float, hi: float) -> float:
    if v < lo:
        v = 2.0 * lo - v
    if v > hi:
        v = 2.0 * hi - v
    return min(max(v, lo), hi)


def move_params(model: CartPoleModel, shrink: float, floor: NDArray[np.float64]) -> NDArray[np.float64]:
    """The constants of :func:`jitter_and_residuals`, packed once per filter: ``[a,
    floor^2 (2), low (2), high (2), dt, M, g, 1 / sigma_w^2]``."""
    return np.array([shrink, *(np.asarray(floor, dtype=float) ** 2), *model.prior_low,
                     *model.prior_high, model.dt, model.cart_mass, model.gravity,
                     1.0 / model.noise_std ** 2])


@jit(inline=True)
def _residual(x0, x1, x2, x3, u, y0, y1, y2, y3, m, l, dt, cart_mass, gravity, inv_var):
    """``min(||y - f(x, u, m, l)||^2 / sigma_w^2, D2_CAP)`` (a NaN counts as the cap)."""
    p, pd, q, qd = _rk4_components(x0, x1, x2, x3, u, m, l, dt, cart_mass, gravity, trig.sin,
                                   trig.cos, _accelerations)
    r = ((y0 - p) ** 2 + (y1 - pd) ** 2 + (y2 - q) ** 2 + (y3 - qd) ** 2) * inv_var
    return r if r <= D2_CAP else D2_CAP


@jit
def _move_and_residuals(params, particles, weights, copies, z, t, moved, d2):
    shrink, fv0, fv1, lo0, lo1, hi0, hi1, dt, cart_mass, gravity, inv_var = params
    x0, x1, x2, x3, u, y0, y1, y2, y3 = t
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
    h2 = 1.0 - shrink * shrink  # jitter covariance h2 * cov + diag(floor^2), Cholesky:
    k00 = math.sqrt(h2 * s00 + fv0)
    k10 = h2 * s01 / k00 if k00 > 0.0 else 0.0  # no jitter at all: nothing moves
    k11 = math.sqrt(max(h2 * s11 + fv1 - k10 * k10, 0.0))
    f0, f1 = math.sqrt(fv0), math.sqrt(fv1)
    m_, l_ = np.empty(n), np.empty(n)  # contiguous copies: the residual loop vectorises
    for i in range(n):
        if copies[i]:
            m = mean0 + shrink * (particles[i, 0] - mean0) + k00 * z[i, 0]
            l = mean1 + shrink * (particles[i, 1] - mean1) + k10 * z[i, 0] + k11 * z[i, 1]
        else:
            m = particles[i, 0] + f0 * z[i, 0]
            l = particles[i, 1] + f1 * z[i, 1]
        m_[i] = moved[i, 0] = _reflect(m, lo0, hi0)
        l_[i] = moved[i, 1] = _reflect(l, lo1, hi1)
    for i in range(n):
        d2[i] = _residual(x0, x1, x2, x3, u, y0, y1, y2, y3, m_[i], l_[i], dt, cart_mass,
                          gravity, inv_var)
    d2_min = d2[0]
    for i in range(1, n):
        d2_min = min(d2_min, d2[i])
    return d2_min


def jitter_and_residuals(params: NDArray[np.float64], particles: NDArray[np.float64],
                         weights: NDArray[np.float64], copies: NDArray[np.bool_],
                         z: NDArray[np.float64], x_prev: list[float], u: float,
                         x: list[float]) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Jittered particles and their squared Mahalanobis transition residuals.

    With the weighted cloud's mean ``mu`` and covariance ``S``, a particle that is a copy
    made by the last resampling moves by ``theta_i^- = mu + a (theta_i - mu) + K z_i``,
    ``K K^T = (1 - a^2) S + diag(floor^2)`` (Liu-West move plus an isotropic floor), every
    other one by ``theta_i^- = theta_i + floor * z_i``; moves are reflected at and clipped
    into the prior box. Then ``d2_i = ||x - f(x_prev, u, theta_i^-)||^2 / sigma_w^2``
    (capped at :data:`D2_CAP`).

    Args:
        params: :func:`move_params` (model constants, ``a``, floor [kg, m]).
        particles: ``(N, 2)`` [kg, m]; weights: ``(N,)`` normalised; copies: ``(N,)``
            bool, which particles are copies (see :func:`gather`); z: ``(N, 2)``
            standard normal draws.
        x_prev, x: 4 floats each [m, m/s, rad, rad/s]; u: force [N].

    Returns:
        ``(moved (N, 2), d2 (N,), min d2)``.
    """
    n = particles.shape[0]
    moved, d2 = np.empty((n, 2)), np.empty(n)
    d2_min = _move_and_residuals(params, particles, readonly(weights), readonly(copies), z,
                                 np.array([*x_prev, u, *x]), moved, d2)
    return moved, d2, d2_min


@jit
def accumulate_loglik(params, m, l, transitions, log_z, log_lik, slack):
    """Replay transitions at fixed parameter points (the grid posterior's and the anytime
    ambiguity set's kernel).

    For every point ``i`` and transition ``j`` in order: ``log_lik[i] -= d2_ij / 2`` with
    ``d2_ij = ||y_j - f(x_j, u_j, m_i, l_i)||^2 / sigma_w^2`` (capped at :data:`D2_CAP`),
    then ``slack[i] = min(slack[i], log_lik[i] - log_z[j])`` (``log_z[j] = -inf`` leaves
    ``slack`` as it is). In place.

    Args:
        params: :func:`move_params` (only its model constants are used).
        m, l: ``(P,)`` points [kg], [m]; any values, also outside the prior box.
        transitions: ``(K, 9)`` rows ``[x (4), u, y (4)]`` [SI units].
        log_z: ``(K,)`` the log normaliser each step's slack is measured against.
        log_lik, slack: ``(P,)`` in/out.
    """
    dt, cart_mass, gravity, inv_var = params[7], params[8], params[9], params[10]
    for j in range(transitions.shape[0]):
        x0, x1, x2, x3, u, y0, y1, y2, y3 = transitions[j]
        lz = log_z[j]
        for i in range(m.shape[0]):
            log_lik[i] -= 0.5 * _residual(x0, x1, x2, x3, u, y0, y1, y2, y3, m[i], l[i], dt,
                                          cart_mass, gravity, inv_var)
            slack[i] = min(slack[i], log_lik[i] - lz)


@jit
def point_ssr(params, m, l, transitions):
    """``SSR = sum_j d2_j`` of the transitions ``(K, 9)`` at one point ``(m, l)``, as
    ``-2 log L`` of :func:`accumulate_loglik` (the same sum, the same bits) without its
    arrays: the misspecification test's per-step bound."""
    dt, cart_mass, gravity, inv_var = params[7], params[8], params[9], params[10]
    log_lik = 0.0
    for j in range(transitions.shape[0]):
        x0, x1, x2, x3, u, y0, y1, y2, y3 = transitions[j]
        log_lik -= 0.5 * _residual(x0, x1, x2, x3, u, y0, y1, y2, y3, m, l, dt, cart_mass,
                                   gravity, inv_var)
    return -2.0 * log_lik


@jit
def grid_summary(m, l, log_lik, slack, log_w, log_w2, bulk, threshold, log_volume, peak):
    """What the grid posterior needs after an update, in one pass over its nodes.

    With ``log Z = min(lse(log_lik + log_w), lse(log_lik + log_w2)) - log_volume`` (the
    trapezoidal rule on all nodes and on every second one, ``log_w2 = -inf`` elsewhere)
    and the provisional slack ``s_i = min(slack_i, log_lik_i - log Z)``:

    Args:
        peak: the log-likelihood of the likelihood's maximiser found between the nodes
            (``-inf``: none); the "largest log-likelihood" is the larger of it and the nodes'.

    Returns:
        ``(log Z, |difference of the two rules' logs|, box (4,), n_box, set_box (4,),
        n_set, node_top)``: ``box = [m_lo, l_lo, m_hi, l_hi]`` bounds the nodes with
        ``log_lik >= max - bulk`` (and, while one of them is, those with
        ``s_i >= threshold``); ``set_box`` those with ``s_i >= threshold``; ``n_*`` count
        them; ``node_top`` is the nodes' largest log-likelihood. While no node is within
        ``bulk`` of ``peak`` the grid does not resolve the peak (and ``log Z`` is an
        under-estimate): the set's nodes then do not say where the grid should go.
    """
    n = log_lik.shape[0]
    node_top = -np.inf
    for i in range(n):
        node_top = max(node_top, log_lik[i])
    top = node_top
    fine = coarse = 0.0
    for i in range(n):
        d = log_lik[i] - top
        if d > -80.0:  # below: < 1e-34 of the peak, left out (Z is under-estimated: safe)
            fine += math.exp(d + log_w[i])
            coarse += math.exp(d + log_w2[i])
    log_fine = top + math.log(fine)
    # a peak narrower than two node spacings can miss every second node: the coarse rule
    # then sees nothing (log 0) and cannot check the fine one, which is used alone (the
    # set is then the few nodes at the peak, and the box zooms onto them)
    log_coarse = top + math.log(coarse) if coarse > 0.0 else log_fine
    log_z = min(log_fine, log_coarse) - log_volume
    resolved = node_top >= max(top, peak) - bulk
    top = max(top, peak)
    box = np.array([np.inf, np.inf, -np.inf, -np.inf])
    set_box = box.copy()
    n_box = n_set = 0
    for i in range(n):
        in_set = min(slack[i], log_lik[i] - log_z) >= threshold
        if (in_set and resolved) or log_lik[i] >= top - bulk:
            n_box += 1
            box[0], box[1] = min(box[0], m[i]), min(box[1], l[i])
            box[2], box[3] = max(box[2], m[i]), max(box[3], l[i])
        if in_set:
            n_set += 1
            set_box[0], set_box[1] = min(set_box[0], m[i]), min(set_box[1], l[i])
            set_box[2], set_box[3] = max(set_box[2], m[i]), max(set_box[3], l[i])
    return log_z, abs(log_fine - log_coarse), box, n_box, set_box, n_set, node_top


@jit
def grid_step(params, m, l, row, no_z, log_lik, slack, log_w, log_w2, bulk, threshold,
              log_volume, resolved_nodes):
    """The grid posterior's update by one transition ``row (9,)`` in one call:
    :func:`accumulate_loglik` at its nodes, whether they resolve the likelihood's peak (at
    least ``resolved_nodes`` of them within ``bulk`` of the best node) and
    :func:`grid_summary` without a peak between the nodes.

    Returns:
        ``(resolved, best node, the summary)``; without ``resolved`` the caller finds the
        peak and summarises again.
    """
    accumulate_loglik(params, m, l, row.reshape(1, row.shape[0]), no_z, log_lik, slack)
    best = 0
    for i in range(1, log_lik.shape[0]):
        if log_lik[i] > log_lik[best]:
            best = i
    floor = log_lik[best] - bulk
    near = 0
    for i in range(log_lik.shape[0]):
        if log_lik[i] >= floor:
            near += 1
    summary = grid_summary(m, l, log_lik, slack, log_w, log_w2, bulk, threshold, log_volume,
                           -np.inf)
    return near >= resolved_nodes, best, summary


@jit
def normalise(log_w, d2, beta, out_log_w, out_w):
    """``log w_i' = log w_i - beta d2_i / 2`` normalised (log-sum-exp) into ``out_log_w``
    and ``out_w``; returns ``(ESS, log sum_i exp(log w_i - beta d2_i / 2))``."""
    top = -np.inf
    for i in range(d2.shape[0]):
        out_log_w[i] = log_w[i] - 0.5 * beta * d2[i]
        top = max(top, out_log_w[i])
    acc = 0.0
    for i in range(d2.shape[0]):
        out_w[i] = math.exp(out_log_w[i] - top)
        acc += out_w[i]
    log_sum = top + math.log(acc)
    sq = 0.0
    for i in range(d2.shape[0]):
        out_log_w[i] -= log_sum
        out_w[i] /= acc
        sq += out_w[i] * out_w[i]
    return 1.0 / sq, log_sum


@jit
def _merge_argsort(keys):
    """The stable permutation ``(k,)`` that sorts finite ``keys (k,)`` ascending (a
    bottom-up merge sort): the same as ``np.argsort(keys, kind="stable")``, whose compiled
    form numba re-optimises inside every kernel that calls it (so replacing it shortens the
    cold compile: docs/performance.md)."""
    k = keys.shape[0]
    idx = np.arange(k)
    tmp = np.empty(k, dtype=np.intp)
    width = 1
    while width < k:
        for lo in range(0, k, 2 * width):
            mid, hi = min(lo + width, k), min(lo + 2 * width, k)
            i, j, o = lo, mid, lo
            while o < hi:  # on equal keys the left run's index first: stable
                if j >= hi or (i < mid and not keys[idx[j]] < keys[idx[i]]):
                    tmp[o] = idx[i]
                    i += 1
                else:
                    tmp[o] = idx[j]
                    j += 1
                o += 1
        idx, tmp = tmp, idx
        width *= 2
    return idx


@jit
def _ascending(keys):
    """The stable permutation ``(k,)`` that sorts finite ``keys (k,)`` ascending: a counting
    sort into ``k`` equal-width buckets, then an insertion sort that only reorders within
    buckets (O(k) for spread-out keys, with few mispredicted branches; a bucket of more
    than 32 keys falls back to :func:`_merge_argsort`)."""
    k = keys.shape[0]
    if k < 2:
        return np.zeros(k, dtype=np.intp)
    lo = hi = keys[0]
    for i in range(k):
        lo = min(lo, keys[i])
        hi = max(hi, keys[i])
    scale = k / (hi - lo) if hi > lo else 0.0
    bucket = np.empty(k, dtype=np.intp)
    start = np.zeros(k + 1, dtype=np.intp)
    for i in range(k):
        bucket[i] = min(int((keys[i] - lo) * scale), k - 1)
        start[bucket[i] + 1] += 1
    for b in range(k):
        if start[b + 1] > 32:
            return _merge_argsort(keys)
        start[b + 1] += start[b]
    out = np.empty(k, dtype=np.intp)
    for i in range(k):
        out[start[bucket[i]]] = i
        start[bucket[i]] += 1
    for j in range(1, k):
        v = out[j]
        i = j - 1
        while i >= 0 and keys[out[i]] > keys[v]:
            out[i + 1] = out[i]
            i -= 1
        out[i + 1] = v
    return out


@jit
def _tails(values, weights, target, bins=1024):
    """The particles in the lower and in the upper tail of ``values`` that hold mass
    ``>= target`` each (found on a ``bins``-cell weighted histogram, so in O(N)), sorted
    from the outermost inwards: ``(lower indices, upper indices)``."""
    n = values.shape[0]
    lo = hi = values[0]
    for i in range(n):
        lo = min(lo, values[i])
        hi = max(hi, values[i])
    scale = bins / (hi - lo) if hi > lo else 0.0
    hist = np.zeros(bins)
    cell = np.empty(n, dtype=np.intp)
    for i in range(n):
        cell[i] = min(int((values[i] - lo) * scale), bins - 1)
        hist[cell[i]] += weights[i]
    first, acc = 0, hist[0]
    while acc < target and first < bins - 1:
        first += 1
        acc += hist[first]
    last, acc = bins - 1, hist[bins - 1]
    while acc < target and last > 0:
        last -= 1
        acc += hist[last]
    lower, upper = np.empty(n, dtype=np.intp), np.empty(n, dtype=np.intp)
    n_lower = n_upper = 0
    for i in range(n):
        if cell[i] <= first:
            lower[n_lower] = i
            n_lower += 1
        if cell[i] >= last:
            upper[n_upper] = i
            n_upper += 1
    lower, upper = lower[:n_lower], upper[:n_upper]
    return lower[_ascending(values[lower])], upper[_ascending(-values[upper])]


@jit
def eti_box(particles, weights, level, box):
    """Into ``box (2, 2)``: the equal-tail box ``[low, high]`` with joint mass ``>= level``.

    Returns the cloud's :func:`cloud_mass`; ``box`` is only written if that is 1 (within
    1e-9): normalise and call again otherwise (a negative mass flags an invalid cloud).

    The depth of a particle on an axis is the smaller of the mass at-or-below and the
    mass at-or-above it; a particle is kept at trimming ``tau`` iff its depth exceeds
    ``tau`` on both axes. The largest ``tau`` whose kept set has mass ``>= level`` is found
    by removing the particles in order of their smaller depth (equal depths together); the
    box is the bounding box of the kept particles. Since the two tails of an axis are
    disjoint, ``tau <= (1 - level) / 2 + max w``, so only the particles within that mass of
    an end of an axis need a depth: selection, not sorting.
    """
    total = cloud_mass(particles, weights)
    if not abs(total - 1.0) <= 1e-9:
        return total
    n = particles.shape[0]
    target = 0.5 * (1.0 - level) + 2.0 * weights.max() + 1e-12
    depth = np.full(n, np.inf)
    touched = np.empty(n, dtype=np.intp)  # the particles given a finite depth
    n_touched = 0
    kept_mass = 1.0
    for d in range(2):
        for tail in _tails(particles[:, d], weights, target):
            cdf = 0.0
            for i in tail:
                cdf += weights[i]
                if depth[i] == np.inf:
                    touched[n_touched] = i
                    n_touched += 1
                    kept_mass -= weights[i]
                depth[i] = min(depth[i], cdf)
    cut = np.inf  # the particles deep inside on both axes may already be enough
    if kept_mass < level - 1e-12:
        touched = touched[:n_touched]
        order = touched[_ascending(depth[touched])]
        kept_mass, j = 1.0, 0
        while j < n_touched:  # remove the shallowest group of equal depth while enough is left
            group_mass, k = 0.0, j
            while k < n_touched and depth[order[k]] == depth[order[j]]:
                group_mass += weights[order[k]]
                k += 1
            if kept_mass - group_mass < level - 1e-12:
                cut = depth[order[j]]
                break
            kept_mass -= group_mass
            j = k
    box[0, :] = np.inf
    box[1, :] = -np.inf
    for i in range(n):
        if depth[i] >= cut:
            for d in range(2):
                box[0, d] = min(box[0, d], particles[i, d])
                box[1, d] = max(box[1, d], particles[i, d])
    return total


@jit
def invert_cdf(weights, offsets, step, spacing, out):
    """Into ``out (n,)``: index ``i`` with ``cdf[i-1] <= t_j < cdf[i]`` for the positions
    ``t_j = offsets[j * step] + j * spacing`` in ``[0, 1)``, ascending in ``j`` (sorted
    uniforms: ``step = 1, spacing = 0``; one offset shared by a grid: ``step = 0``). One
    merge walk, O(N + n), that stops at the last particle, as if the last cdf value were
    1: round-off cannot index out of range. (Kernels write into given arrays: returning
    new ones costs more.)"""
    n = weights.shape[0]
    i, cdf = 0, weights[0]
    for j in range(out.shape[0]):
        position = offsets[j * step] + j * spacing
        while position >= cdf and i < n - 1:
            i += 1
            cdf += weights[i]
        out[j] = i


@jit
def gather(particles, indices, out, copies):
    """``out = particles[indices]`` ``(n, 2)``; ``copies (n,)``: whether ``indices[j]``
    already occurred before ``j`` (the offspring to rejuvenate)."""
    seen = np.zeros(particles.shape[0], dtype=np.bool_)
    for j in range(indices.shape[0]):
        k = indices[j]
        out[j, 0] = particles[k, 0]
        out[j, 1] = particles[k, 1]
        copies[j] = seen[k]
        seen[k] = True


@jit
def cloud_mass(particles, weights):
    """Total weight of a cloud, or -1 if a particle is not finite or a weight is negative
    or not finite (one pass instead of several NumPy reductions)."""
    total = 0.0
    for i in range(particles.shape[0]):
        if not (math.isfinite(particles[i, 0]) and math.isfinite(particles[i, 1])
                and math.isfinite(weights[i]) and weights[i] >= 0.0):
            return -1.0
        total += weights[i]
    return total


@jit
def weighted_moments(points, weights):
    """Mean ``(2,)`` and covariance ``(2, 2)`` of the weighted points ``(N, 2)`` (weights
    ``(N,)`` summing to 1), summed in index order (no BLAS: the same on every CPU)."""
    mean = np.zeros(2)
    for i in range(points.shape[0]):
        mean[0] += weights[i] * points[i, 0]
        mean[1] += weights[i] * points[i, 1]
    cov = np.zeros((2, 2))
    for i in range(points.shape[0]):
        c0, c1 = points[i, 0] - mean[0], points[i, 1] - mean[1]
        cov[0, 0] += weights[i] * c0 * c0
        cov[0, 1] += weights[i] * c0 * c1
        cov[1, 1] += weights[i] * c1 * c1
    cov[1, 0] = cov[0, 1]
    return mean, cov
