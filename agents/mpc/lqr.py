"""LQR at the upright: the Riccati terminal cost ``x^T P x`` and terminal law ``u = -K x``.

The upright linearisation of :func:`riskmpc.envs.dynamics.upright_linearization` is
discretised by the exact zero-order hold over ``dt``; Q and R are the paper's. An
:class:`LqrTable` tabulates ``P`` and ``K`` on a grid over the prior box once, so that a
controller can look them up for its parameter scenarios every step (bilinear
interpolation, clamped to the box) instead of solving one Riccati equation per scenario.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskmpc.envs.dynamics import upright_linearization
from riskmpc.envs.model import CartPoleModel
from riskmpc.jit import jit


def discrete_lqr(model: CartPoleModel, theta: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(P (4, 4), K (4,))`` of the discrete-time LQR at the upright for ``theta (2,)``.

    ``P`` solves the discrete algebraic Riccati equation; ``u = -K (x - x*)`` is optimal
    for the linearised plant with the paper's Q and R (see :func:`discrete_lqr_batch`).
    """
    p, k = discrete_lqr_batch(model, np.asarray(theta, dtype=float).reshape(1, 2))
    return p[0], k[0]


def discrete_lqr_batch(model: CartPoleModel, thetas: ArrayLike, *, tol: float = 1e-13,
                       max_iterations: int = 60) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`discrete_lqr` for ``thetas (S, 2)`` at once: ``(P (S, 4, 4), K (S, 4))``.

    The zero-order-hold discretisation is the exponential of the 5 x 5 matrix
    ``[[A, B], [0, 0]] dt`` (scaling and squaring of its Taylor series); the Riccati
    equation is solved by the structured doubling algorithm (Chu, Fan and Lin 2005:
    ``A' = A W^-1 A``, ``G' = G + A W^-1 G A^T``, ``H' = H + A^T H W^-1 A`` with
    ``W = I + G H``, from ``A = A_d``, ``G = B_d R^-1 B_d^T``, ``H = Q``; ``H -> P``
    quadratically). All of it is compiled fixed-order arithmetic (:func:`_lqr`), so the
    table is the same on every CPU; it agrees with ``scipy.linalg.solve_discrete_are`` to
    ~1e-13 (tested).

    Raises:
        ValueError: the doubling did not converge in ``max_iterations``.
    """
    thetas = np.asarray(thetas, dtype=float).reshape(-1, 2)
    p = np.empty((len(thetas), 4, 4))
    k = np.empty((len(thetas), 4))
    for i, theta in enumerate(thetas):
        a, b = upright_linearization(theta, cart_mass=model.cart_mass, gravity=model.gravity)
        if not _lqr(a, b, np.asarray(model.state_weights, dtype=float),
                    float(model.control_weight), float(model.dt), tol, max_iterations,
                    p[i], k[i]):
            raise ValueError(f"the Riccati doubling did not converge in {max_iterations} "
                             f"iterations (theta = {tuple(float(v) for v in theta)})")
    return p, k


@jit
def _matmul(a, b, out):
    """``out = a @ b`` for square matrices, summed in index order."""
    n = a.shape[0]
    for i in range(n):
        for j in range(n):
            total = 0.0
            for r in range(n):
                total += a[i, r] * b[r, j]
            out[i, j] = total


@jit
def _solve_into(w, rhs, out):
    """``out = w^-1 rhs`` (``w (n, n)``, ``rhs (n, n)``) by Gaussian elimination with
    partial pivoting; ``w`` and ``rhs`` are left unchanged."""
    n = w.shape[0]
    a = w.copy()
    for i in range(n):
        for j in range(n):
            out[i, j] = rhs[i, j]
    for col in range(n):
        pivot = col
        for r in range(col + 1, n):
            if abs(a[r, col]) > abs(a[pivot, col]):
                pivot = r
        if pivot != col:
            for c in range(n):
                a[col, c], a[pivot, c] = a[pivot, c], a[col, c]
                out[col, c], out[pivot, c] = out[pivot, c], out[col, c]
        for r in range(col + 1, n):
            factor = a[r, col] / a[col, col]
            for c in range(col, n):
                a[r, c] -= factor * a[col, c]
            for c in range(n):
                out[r, c] -= factor * out[col, c]
    for r in range(n - 1, -1, -1):
        for c in range(n):
            total = out[r, c]
            for q in range(r + 1, n):
                total -= a[r, q] * out[q, c]
            out[r, c] = total / a[r, r]


@jit
def _expm(a):
    """``exp(a)`` of a small square matrix: its Taylor series (to 30 terms, stopped once
    a term no longer changes the sum) after scaling by ``2^-s`` so that ``|a| 2^-s <= 1/2``,
    then ``s`` squarings."""
    n = a.shape[0]
    norm = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += abs(a[i, j])
        norm = max(norm, row)
    squarings = 0
    while norm > 0.5:
        norm *= 0.5
        squarings += 1
    scale = 0.5 ** squarings
    x = a * scale
    out = np.eye(n)
    term = np.eye(n)
    nxt = np.empty((n, n))
    for order in range(1, 31):
        _matmul(term, x, nxt)
        changed = False
        for i in range(n):
            for j in range(n):
                term[i, j] = nxt[i, j] / order
                before = out[i, j]
                out[i, j] += term[i, j]
                changed = changed or out[i, j] != before
        if not changed:
            break
    for _ in range(squarings):
        _matmul(out, out, nxt)
        out[:, :] = nxt
    return out


@jit
def _lqr(a, b, q_diag, r, dt, tol, max_iterations, p_out, k_out):
    """The discrete LQR of ``(A (4, 4), B (4,))`` under zero-order hold over ``dt`` [s]
    with ``Q = diag(q_diag)``, ``R = r``: ``P`` into ``p_out (4, 4)``, ``K`` into
    ``k_out (4,)``. Returns False if the doubling did not converge."""
    big = np.zeros((5, 5))
    for i in range(4):
        for j in range(4):
            big[i, j] = a[i, j] * dt
        big[i, 4] = b[i] * dt
    phi = _expm(big)
    ad = phi[:4, :4].copy()
    bd = phi[:4, 4].copy()
    a_k = ad.copy()
    g_k = np.empty((4, 4))
    h_k = np.zeros((4, 4))
    for i in range(4):
        h_k[i, i] = q_diag[i]
        for j in range(4):
            g_k[i, j] = bd[i] * bd[j] / r
    w = np.empty((4, 4))
    w_a = np.empty((4, 4))
    w_g = np.empty((4, 4))
    t1 = np.empty((4, 4))
    t2 = np.empty((4, 4))
    a_t = np.empty((4, 4))
    converged = False
    for _ in range(max_iterations):
        _matmul(g_k, h_k, w)
        for i in range(4):
            w[i, i] += 1.0
        _solve_into(w, a_k, w_a)
        _solve_into(w, g_k, w_g)
        for i in range(4):
            for j in range(4):
                a_t[i, j] = a_k[j, i]
        _matmul(a_t, h_k, t1)
        _matmul(t1, w_a, t2)  # A^T H W^-1 A
        change, size = 0.0, 0.0
        for i in range(4):
            for j in range(4):
                h_new = h_k[i, j] + t2[i, j]
                change = max(change, abs(h_new - h_k[i, j]))
                size = max(size, abs(h_new))
                h_k[i, j] = h_new
        _matmul(a_k, w_g, t1)
        _matmul(t1, a_t, t2)  # A W^-1 G A^T
        for i in range(4):
            for j in range(4):
                g_k[i, j] += t2[i, j]
        _matmul(a_k, w_a, t1)
        a_k[:, :] = t1
        if change <= tol * size:
            converged = True
            break
    for i in range(4):
        for j in range(4):
            p_out[i, j] = 0.5 * (h_k[i, j] + h_k[j, i])
    pb = np.zeros(4)
    for i in range(4):
        for j in range(4):
            pb[i] += p_out[i, j] * bd[j]
    denominator = r
    for i in range(4):
        denominator += bd[i] * pb[i]
    for j in range(4):
        total = 0.0
        for i in range(4):
            total += pb[i] * ad[i, j]
        k_out[j] = total / denominator
    return converged


@jit
def _bilinear(p_grid, k_grid, low, high, thetas, p_out, k_out):
    """Bilinear lookup of ``p_grid (G, G, 4, 4)`` and ``k_grid (G, G, 4)`` on the lattice
    over ``[low, high]`` at ``thetas (S, 2)`` (clamped to the box), into ``p_out (S, 4, 4)``
    and ``k_out (S, 4)``."""
    grid = p_grid.shape[0]
    for s in range(thetas.shape[0]):
        pos_m = (min(max(thetas[s, 0], low[0]), high[0]) - low[0]) / (high[0] - low[0])
        pos_l = (min(max(thetas[s, 1], low[1]), high[1]) - low[1]) / (high[1] - low[1])
        pos_m *= grid - 1
        pos_l *= grid - 1
        im = min(int(pos_m), grid - 2)
        il = min(int(pos_l), grid - 2)
        fm = pos_m - im
        fl = pos_l - il
        c00, c10 = (1 - fm) * (1 - fl), fm * (1 - fl)
        c01, c11 = (1 - fm) * fl, fm * fl
        for i in range(4):
            for j in range(4):
                p_out[s, i, j] = (c00 * p_grid[im, il, i, j] + c10 * p_grid[im + 1, il, i, j]
                                  + c01 * p_grid[im, il + 1, i, j]
                                  + c11 * p_grid[im + 1, il + 1, i, j])
            k_out[s, i] = (c00 * k_grid[im, il, i] + c10 * k_grid[im + 1, il, i]
                           + c01 * k_grid[im, il + 1, i] + c11 * k_grid[im + 1, il + 1, i])


@functools.lru_cache(maxsize=8)
def lqr_table(model: CartPoleModel, grid: int = 9) -> LqrTable:
    """The (cached) :class:`LqrTable` of ``model``: built once per model and grid."""
    return LqrTable(model, grid)


class LqrTable:
    """``P`` and ``K`` on a ``grid x grid`` lattice over the model's prior box.

    Args:
        model: the public model. grid: points per axis (>= 2).
    """

    def __init__(self, model: CartPoleModel, grid: int = 9) -> None:
        self.low = np.asarray(model.prior_low, dtype=float)
        self.high = np.asarray(model.prior_high, dtype=float)
        self.grid = int(grid)
        axes = [np.linspace(lo, hi, self.grid) for lo, hi in zip(self.low, self.high, strict=True)]
        m, l = np.meshgrid(*axes, indexing="ij")
        p, k = discrete_lqr_batch(model, np.stack([m.ravel(), l.ravel()], axis=-1))
        self._p = p.reshape(self.grid, self.grid, 4, 4)
        self._k = k.reshape(self.grid, self.grid, 4)

    def lookup(self, thetas: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(P (S, 4, 4), K (S, 4))`` for ``thetas (S, 2)``, bilinear in the grid."""
        thetas = np.asarray(thetas, dtype=float).reshape(-1, 2)
        p, k = np.empty((len(thetas), 4, 4)), np.empty((len(thetas), 4))
        _bilinear(self._p, self._k, self.low, self.high, thetas, p, k)
        return p, k


class LazyLqrTable:
    """``P`` and ``K`` bilinear on a geometric lattice (ratio ``ratio`` per node and axis)
    over any positive theta, each node solved when a lookup first needs it: for a support
    too wide to tabulate up front (after a misspecification recovery widened it), only the
    nodes near the scenarios are ever solved.

    Args:
        model: the public model. ratio: node spacing, > 1 (1.02: 2 % apart).
    """

    def __init__(self, model: CartPoleModel, ratio: float = 1.02) -> None:
        if not ratio > 1.0:
            raise ValueError(f"ratio must be > 1, got {ratio!r}")
        self.model, self._log_ratio = model, math.log(ratio)
        self._nodes: dict[tuple[int, int], tuple[NDArray[np.float64], NDArray[np.float64]]] = {}

    def lookup(self, thetas: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(P (S, 4, 4), K (S, 4))`` for ``thetas (S, 2)`` (positive), bilinear in
        ``log theta`` between the four nodes around each."""
        # libm's scalar log / exp, not NumPy's (which dispatches SIMD loops by CPU)
        given = np.asarray(thetas, dtype=float)
        pos = np.array([math.log(v) for v in given.ravel()]).reshape(given.shape) / self._log_ratio
        base = np.floor(pos).astype(int)
        frac = pos - base
        corners = [(int(i) + a, int(j) + b) for i, j in base for a in (0, 1) for b in (0, 1)]
        missing = sorted({c for c in corners if c not in self._nodes})
        if missing:
            at = np.array([[math.exp(i * self._log_ratio), math.exp(j * self._log_ratio)]
                           for i, j in missing])
            p, k = discrete_lqr_batch(self.model, at)
            self._nodes.update({c: (p[n], k[n]) for n, c in enumerate(missing)})
        fm, fl = frac[:, 0, None], frac[:, 1, None]
        w = np.hstack([(1 - fm) * (1 - fl), (1 - fm) * fl, fm * (1 - fl), fm * fl])  # (S, 4)
        nodes = [self._nodes[c] for c in corners]
        p = np.array([n[0] for n in nodes]).reshape(len(base), 4, 4, 4)
        k = np.array([n[1] for n in nodes]).reshape(len(base), 4, 4)
        p_out, k_out = w[:, 0, None, None] * p[:, 0], w[:, 0, None] * k[:, 0]
        for c in range(1, 4):  # the corners in order, elementwise: no BLAS, the same on any CPU
            p_out += w[:, c, None, None] * p[:, c]
            k_out += w[:, c, None] * k[:, c]
        return p_out, k_out
