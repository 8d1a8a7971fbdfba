"""Does any theta in the support explain the transitions? A goodness-of-fit test, and the
fits a learner needs to widen its support or forget.

The full state is observed and the process noise is ``N(0, sigma_w^2 I_4)``, so under the
true theta* the scaled residuals ``r_j = (x_j - f(x_{j-1}, u_{j-1}, theta*)) / sigma_w``
are independent standard normals, whatever inputs a closed loop chose from the past.
Hence ``SSR_n(theta*) = sum_{j<=n} ||r_j||^2 ~ chi^2(4 n)`` exactly, and for every theta* in
a box ``B``,

    min_{theta in B} SSR_n(theta) <= SSR_n(theta*).

:class:`MisspecificationTest` rejects "one theta in ``B`` generated these n transitions"
when that minimum exceeds the ``1 - alpha_n`` quantile of ``chi^2(4 n)``, with
``alpha_n = alpha / (n (n + 1))``. The ``alpha_n`` sum to ``alpha``, so with theta* in
``B`` the test fires at any step of the episode with probability at most ``alpha``
(a union bound: time-uniform, conservative). The minimum is evaluated lazily: the
statistic at the learner's own estimate bounds it from above, so the exact fit (a
grid over ``B`` and a bounded quasi-Newton polish from its best node,
:meth:`MisspecificationTest.fit`) runs only when that bound exceeds the threshold.
An inexact fit can only over-estimate the minimum, so the polish is kept together with
the estimate's own value; the smallest is used.

The test fires for a truth outside the prior box (the data fit no theta in it) and
after the parameters changed during the episode (no single theta fits the transitions
before and after the change), the two cases a learner recovers from by widening its
support or by forgetting old transitions (see :mod:`riskmpc.agents.mpc.agent`).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskmpc.agents.estimation import kernels
from riskmpc.envs.model import CartPoleModel


def geomspace(start: float, stop: float, num: int) -> NDArray[np.float64]:
    """``np.geomspace(start, stop, num)`` for ``0 < start``, ``0 < stop``, ``num >= 2``
    (``(num,)``, the ends exactly ``start`` and ``stop``), with libm's scalar ``log10``
    and ``pow`` in place of NumPy's loops: on a CPU with AVX-512 NumPy computes them with
    SIMD code of its own that rounds differently (a recovery's grid, and so the episode,
    would move with the CPU); elsewhere NumPy's loops call libm, so the numbers are the
    same as ``np.geomspace``'s."""
    exponents = np.linspace(math.log10(start), math.log10(stop), num)  # exact arithmetic
    out = np.array([math.pow(10.0, e) for e in exponents.tolist()])
    out[0], out[-1] = start, stop
    return out


@functools.lru_cache(maxsize=4096)
def threshold(n: int, alpha: float) -> float:
    """The test's threshold on ``SSR_n``: the ``1 - alpha / (n (n + 1))`` quantile of
    ``chi^2(4 n)``."""
    # scipy.stats.chi2.isf computes exactly this, but every evaluation worker would import
    # scipy.stats for it; scipy.special costs nothing more (scipy.optimize has imported it)
    from scipy.special import chdtri

    return float(chdtri(4 * n, alpha / (n * (n + 1.0))))


class MisspecificationTest:
    """The transitions since the last :meth:`reset` and the test on them.

    Args:
        model: the public model (dynamics and ``noise_std > 0``).
        alpha: the test's false-alarm probability over an episode, in (0, 1).
        grid: nodes per axis of :meth:`fit`'s search grid (>= 3).
    """

    def __init__(self, model: CartPoleModel, *, alpha: float = 0.01, grid: int = 21) -> None:
        if model.noise_std == 0.0:
            raise ValueError("model.noise_std is 0: residuals cannot be scaled; the "
                             "misspecification test needs noise_std > 0")
        if not 0.0 < alpha < 1.0:
            raise ValueError(f"alpha must lie in (0, 1), got {alpha!r}")
        if int(grid) != grid or grid < 3:
            raise ValueError(f"grid must be an integer >= 3, got {grid!r}")
        self.model, self.alpha, self.grid = model, float(alpha), int(grid)
        self._params = kernels.move_params(model, 1.0, np.zeros(2))  # only its constants are used
        self.reset()

    def reset(self, transitions: NDArray[np.float64] | None = None) -> None:
        """Start over, from no transitions or the rows ``(n, 9)`` ``[x_prev, u, x]``."""
        self._rows = np.empty((128, 9))
        self.n = 0
        for row in () if transitions is None else transitions:
            self.add(row[:4], float(row[4]), row[5:])

    @property
    def transitions(self) -> NDArray[np.float64]:
        """The stored transitions ``(n, 9)``: ``x_prev (4), u (1), x (4)`` per row (a copy)."""
        return self._rows[:self.n].copy()

    def add(self, x_prev: ArrayLike, u_prev: float, x: ArrayLike) -> None:
        """Store the transition ``x_prev --u_prev--> x`` ((4,) states, force [N])."""
        if self.n == len(self._rows):
            self._rows = np.vstack([self._rows, np.empty_like(self._rows)])
        self._rows[self.n, :4] = x_prev
        self._rows[self.n, 4] = u_prev
        self._rows[self.n, 5:] = x
        self.n += 1

    def ssr(self, thetas: ArrayLike, rows: slice = slice(None)) -> NDArray[np.float64]:
        """``SSR`` of each ``thetas (..., 2)`` [kg, m] over the stored transitions (those
        of ``rows`` only, a slice of them, if given); shape ``(...)``. Compiled: the grid
        posterior's likelihood kernel
        (:func:`~riskmpc.agents.estimation.kernels.accumulate_loglik`), ``SSR = -2 log L``."""
        data = self._rows[:self.n][rows]
        thetas = np.asarray(thetas, dtype=float)
        flat = thetas.reshape(-1, 2)
        log_lik, slack = np.zeros(len(flat)), np.full(len(flat), np.inf)
        kernels.accumulate_loglik(self._params, np.ascontiguousarray(flat[:, 0]),
                                  np.ascontiguousarray(flat[:, 1]), data,
                                  np.full(len(data), -np.inf), log_lik, slack)
        return (-2.0 * log_lik).reshape(thetas.shape[:-1])

    def rejects(self, theta_hat: ArrayLike, low: ArrayLike, high: ArrayLike) -> bool:
        """Whether the test rejects "one theta in the box ``[low, high]`` generated the
        stored transitions"; ``theta_hat (2,)``: the learner's estimate (in the box),
        which bounds the minimum from above (see the module docstring)."""
        if self.n == 0:
            return False
        limit = threshold(self.n, self.alpha)
        m, l = (float(v) for v in np.asarray(theta_hat, dtype=float).reshape(2))
        if kernels.point_ssr(self._params, m, l, self._rows[:self.n]) <= limit:
            return False
        return self.fit(low, high)[1] > limit

    def consistent_box(self, low: ArrayLike, high: ArrayLike
                       ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """The box ``(low (2,), high (2,))`` of the thetas in ``[low, high]`` that the test
        does not reject, or None if it rejects the best fit (:meth:`fit`).

        A geometric grid around the best fit, grown until the thetas it does not reject
        lie inside it, gives their bounding box, padded by one node spacing and clipped
        to ``[low, high]``."""
        low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
        best, value = self.fit(low, high)
        limit = threshold(max(self.n, 1), self.alpha)
        if value > limit:
            return None
        reach = np.full(2, 1.02)  # the local grid spans [best / reach, best * reach]
        for _ in range(12):
            lo, hi = np.maximum(best / reach, low), np.minimum(best * reach, high)
            nodes = self._nodes(lo, hi)
            ok = nodes[self.ssr(nodes) <= limit]
            ok = np.vstack([ok, best[None]])
            at_edge = ((ok.min(axis=0) <= lo) & (lo > low)) | ((ok.max(axis=0) >= hi) & (hi < high))
            if not at_edge.any():
                break
            reach = np.where(at_edge, reach ** 2, reach)
        step = np.array([math.pow(r, 1.0 / (self.grid - 1)) for r in (hi / lo).tolist()])
        return np.maximum(ok.min(axis=0) / step, low), np.minimum(ok.max(axis=0) * step, high)

    def change_point(self, low: ArrayLike, high: ArrayLike, window: int) -> int:
        """How many of the last stored transitions came after a change of theta: the
        ``w`` in ``1 .. min(window, n - 1)`` that minimises ``SSR(first n - w) + SSR(last
        w)``, each the best fit in ``[low, high]`` (:meth:`fit`): the maximum-likelihood
        split into two segments of one theta each, under the Gaussian noise. 1 for
        ``n <= 1``."""
        n = self.n
        best_w, best_value = 1, math.inf
        for w in range(1, min(int(window), n - 1) + 1):
            value = (self.fit(low, high, slice(None, n - w))[1]
                     + self.fit(low, high, slice(n - w, None))[1])
            if value < best_value:
                best_w, best_value = w, value
        return best_w

    def _nodes(self, low: NDArray[np.float64], high: NDArray[np.float64]) -> NDArray[np.float64]:
        """The ``(grid^2, 2)`` nodes of the geometric grid over the box ``[low, high]``
        (:func:`geomspace` per axis, mass-major)."""
        axes = [geomspace(a, b, self.grid) for a, b in zip(low.tolist(), high.tolist(), strict=True)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 2)

    def fit(self, low: ArrayLike, high: ArrayLike, rows: slice = slice(None)
            ) -> tuple[NDArray[np.float64], float]:
        """``(theta (2,), SSR)``: the best fit in the box ``[low, high]`` to the stored
        transitions (those of ``rows`` only, if given): the best node of a geometric grid
        over the box, polished by L-BFGS-B within the box."""
        from scipy import optimize  # here: importing riskmpc.agents.estimation need not

        low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
        nodes = self._nodes(low, high)
        values = self.ssr(nodes, rows)
        best = int(np.argmin(values))
        start, start_value = nodes[best], float(values[best])
        scale = high - low  # optimise in box-relative coordinates: m and l differ in scale
        result = optimize.minimize(lambda z: float(self.ssr(low + z * scale, rows)),
                                   (start - low) / scale, method="L-BFGS-B",
                                   bounds=[(0.0, 1.0)] * 2, options={"maxiter": 50})
        polished = low + np.clip(result.x, 0.0, 1.0) * scale
        value = float(self.ssr(polished, rows))
        if not math.isfinite(value) or value > start_value:
            return start, start_value
        return polished, value
