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
from scipy.linalg import expm, solve_discrete_are

from riskmpc.envs.dynamics import upright_linearization
from riskmpc.envs.model import CartPoleModel


def discrete_lqr(model: CartPoleModel, theta: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(P (4, 4), K (4,))`` of the discrete-time LQR at the upright for ``theta (2,)``.

    ``P`` solves the discrete algebraic Riccati equation; ``u = -K (x - x*)`` is optimal
    for the linearised plant with the paper's Q and R.
    """
    a, b = upright_linearization(theta, cart_mass=model.cart_mass, gravity=model.gravity)
    big = np.zeros((5, 5))
    big[:4, :4], big[:4, 4] = a, b
    phi = expm(big * model.dt)
    ad, bd = phi[:4, :4], phi[:4, 4:]
    q, r = np.diag(model.state_weights), np.array([[model.control_weight]])
    p = solve_discrete_are(ad, bd, q, r)
    k = np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)[0]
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
        self._p = np.empty((self.grid, self.grid, 4, 4))
        self._k = np.empty((self.grid, self.grid, 4))
        for i, m in enumerate(axes[0]):
            for j, l in enumerate(axes[1]):
                self._p[i, j], self._k[i, j] = discrete_lqr(model, (m, l))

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
