"""LQR at the upright: the Riccati terminal cost ``x^T P x`` and terminal law ``u = -K x``.

The upright linearisation of :func:`riskmpc.envs.dynamics.upright_linearization` is
discretised by the exact zero-order hold over ``dt``; Q and R are the paper's. An
:class:`LqrTable` tabulates ``P`` and ``K`` on a grid over the prior box once, so that a
controller can look them up for its parameter scenarios every step (bilinear
interpolation, clamped to the box) instead of solving one Riccati equation per scenario.
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import expm

from riskmpc.envs.dynamics import upright_linearization
from riskmpc.envs.model import CartPoleModel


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

    The zero-order-hold discretisation is one batched ``expm``; the Riccati equations are
    solved together by the structured doubling algorithm (Chu, Fan and Lin 2005:
    ``A' = A W^-1 A``, ``G' = G + A W^-1 G A^T``, ``H' = H + A^T H W^-1 A`` with
    ``W = I + G H``, from ``A = A_d``, ``G = B_d R^-1 B_d^T``, ``H = Q``; ``H -> P``
    quadratically). It agrees with ``scipy.linalg.solve_discrete_are`` to ~1e-13
    (tested) in a few iterations, and builds the 81-point :class:`LqrTable` in one batched
    pass instead of one ``solve_discrete_are`` per point (timings: docs/performance.md).

    Raises:
        ValueError: the doubling did not converge in ``max_iterations``.
    """
    thetas = np.asarray(thetas, dtype=float).reshape(-1, 2)
    big = np.zeros((len(thetas), 5, 5))
    for i, theta in enumerate(thetas):
        a, b = upright_linearization(theta, cart_mass=model.cart_mass, gravity=model.gravity)
        big[i, :4, :4], big[i, :4, 4] = a, b
    phi = expm(big * model.dt)
    ad, bd = phi[:, :4, :4], phi[:, :4, 4:]
    bd_t = np.swapaxes(bd, 1, 2)
    r = float(model.control_weight)
    a_k, g_k = ad.copy(), bd @ bd_t / r
    h_k = np.broadcast_to(np.diag(model.state_weights), ad.shape).copy()
    eye = np.eye(4)
    for _ in range(max_iterations):
        w = eye + g_k @ h_k
        w_a, w_g = np.linalg.solve(w, a_k), np.linalg.solve(w, g_k)
        a_t = np.swapaxes(a_k, 1, 2)
        h_next = h_k + a_t @ h_k @ w_a
        g_k, a_k = g_k + a_k @ w_g @ a_t, a_k @ w_a
        converged = np.max(np.abs(h_next - h_k)) <= tol * np.max(np.abs(h_next))
        h_k = h_next
        if converged:
            break
    else:
        raise ValueError(f"the Riccati doubling did not converge in {max_iterations} iterations")
    p = 0.5 * (h_k + np.swapaxes(h_k, 1, 2))
    k = np.linalg.solve(r + bd_t @ p @ bd, bd_t @ p @ ad)[:, 0]
    return p, k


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
        self.low, self.high = model.prior_low, model.prior_high
        self.grid = int(grid)
        axes = [np.linspace(lo, hi, self.grid) for lo, hi in zip(self.low, self.high)]
        m, l = np.meshgrid(*axes, indexing="ij")
        p, k = discrete_lqr_batch(model, np.stack([m.ravel(), l.ravel()], axis=-1))
        self._p = p.reshape(self.grid, self.grid, 4, 4)
        self._k = k.reshape(self.grid, self.grid, 4)

    def lookup(self, thetas: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(P (S, 4, 4), K (S, 4))`` for ``thetas (S, 2)``, bilinear in the grid."""
        thetas = np.asarray(thetas, dtype=float)
        pos = (np.clip(thetas, self.low, self.high) - self.low) / (self.high - self.low)
        pos *= self.grid - 1
        i0 = np.minimum(pos.astype(int), self.grid - 2)
        f = pos - i0
        fm, fl = f[:, 0, None, None], f[:, 1, None, None]
        im, il = i0[:, 0], i0[:, 1]
        p = ((1 - fm) * (1 - fl) * self._p[im, il] + fm * (1 - fl) * self._p[im + 1, il]
             + (1 - fm) * fl * self._p[im, il + 1] + fm * fl * self._p[im + 1, il + 1])
        fm, fl = fm[..., 0], fl[..., 0]
        k = ((1 - fm) * (1 - fl) * self._k[im, il] + fm * (1 - fl) * self._k[im + 1, il]
             + (1 - fm) * fl * self._k[im, il + 1] + fm * fl * self._k[im + 1, il + 1])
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
        self.model, self._log_ratio = model, float(np.log(ratio))
        self._nodes: dict[tuple[int, int], tuple[NDArray[np.float64], NDArray[np.float64]]] = {}

    def lookup(self, thetas: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(P (S, 4, 4), K (S, 4))`` for ``thetas (S, 2)`` (positive), bilinear in
        ``log theta`` between the four nodes around each."""
        pos = np.log(np.asarray(thetas, dtype=float)) / self._log_ratio
        base = np.floor(pos).astype(int)
        frac = pos - base
        corners = [(int(i) + a, int(j) + b) for i, j in base for a in (0, 1) for b in (0, 1)]
        missing = sorted({c for c in corners if c not in self._nodes})
        if missing:
            at = np.exp(np.array(missing, dtype=float) * self._log_ratio)
            p, k = discrete_lqr_batch(self.model, at)
            self._nodes.update({c: (p[n], k[n]) for n, c in enumerate(missing)})
        fm, fl = frac[:, 0, None], frac[:, 1, None]
        w = np.hstack([(1 - fm) * (1 - fl), (1 - fm) * fl, fm * (1 - fl), fm * fl])  # (S, 4)
        nodes = [self._nodes[c] for c in corners]
        p = np.array([n[0] for n in nodes]).reshape(len(base), 4, 4, 4)
        k = np.array([n[1] for n in nodes]).reshape(len(base), 4, 4)
        return np.einsum("sn,snij->sij", w, p), np.einsum("sn,sni->si", w, k)
