"""Exact grid posterior over ``theta = (m, l)`` and the time-uniform ambiguity set on it.

The full state is observed, so the likelihood of any theta is exact:
``log L_k(theta) = -1/2 sum_{j<=k} ||x_j - f(x_{j-1}, u_{j-1}, theta)||^2 / sigma_w^2``
(+ a constant that cancels everywhere below). :class:`GridPosterior` keeps ``log L_k`` on
an ``n x n`` grid of nodes over a box ``B_k`` inside the prior support ``Theta`` (a
point-mass filter: no particles, no resampling, no degeneracy).

**Adaptive box.** After each update the box is fitted to the nodes that matter: those
within ``bulk`` of the largest log-likelihood, and those still in the ambiguity set.
When their bounding box (padded by one node spacing, clipped to ``Theta``) is less than
half the box on an axis, or reaches an edge of the box that is not an edge of
``Theta``, the grid moves there and every new node replays all stored transitions
(:func:`~riskmpc.agents.estimation.kernels.accumulate_loglik`): its log-likelihood is
again exact, whatever grids came before.

**Marginal likelihood.** With the uniform prior,
``Z_k = mean over Theta of L_k = |Theta|^-1 int_Theta L_k``, by the trapezoidal rule on the
nodes of ``B_k``. Two approximations, both of which err on the safe side or are
checked: the mass of ``L_k`` outside ``B_k`` is left out (``B_k`` holds every node within
``exp(-bulk)`` of the peak, so this under-estimates ``Z_k``), and a likelihood ridge
narrower than the node spacing makes the rule inaccurate either way; the rule is
therefore also evaluated on every second node and the smaller of the two values is
used (on a resolved grid they agree to ~1e-9; ``quadrature_gap`` reports the
difference of their logs).

**Time-uniform ambiguity set** (Waudby-Smith and Ramdas's prior-posterior-ratio
confidence sequence; Wasserman, Ramdas and Balakrishnan's universal inference). With
``C_k = {theta in Theta : pi_k(theta) >= (1 - l) pi_0(theta)}`` =
``{theta : L_k(theta) >= (1 - l) Z_k}`` and ``A_k = A_{k-1} ∩ C_k``, ``A_0 = Theta``: under
the true theta*, ``pi_0(theta*) / pi_k(theta*) = Z_k / L_k(theta*)`` is a nonnegative
martingale with mean 1 (also under inputs chosen in closed loop from the past), so by
Ville's inequality ``P(theta* in A_k for every k) >= l`` for every theta* in ``Theta``.
A theta is in ``A_k`` iff its *slack* ``min_{j<=k} (log L_j(theta) - log Z_j)`` is
``>= log(1 - l)``; the grid tracks the slack of each node, and :meth:`GridPosterior.contains`
evaluates it exactly at any point by replay. An under-estimated ``Z_j`` only raises the
slack: the set gets larger, never loses theta*.

The planner needs a box: :meth:`GridPosterior.ambiguity_box` is the bounding box of the
nodes in ``A_k``, padded by one node spacing (the set may reach that far between
nodes), clipped to ``Theta`` and intersected with the previous box (so the boxes are
nested, except when a node of the set lies outside the previous box, which was then
under-resolved: see :meth:`GridPosterior._update_box`). It can touch ``Theta``'s boundary
and corners, since the grid's nodes include the edges of its box.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskmpc.agents.estimation import kernels
from riskmpc.agents.estimation.regions import BoxRegion
from riskmpc.envs.model import CartPoleModel

_NO_Z = np.array([-np.inf])  # accumulate_loglik without a slack update
#: the peak search's finite-difference step (in coordinates scaled to the prior box) and
#: its stencil: centre, +-m, +-l, then (+,+), (+,-), (-,+), (-,-)
_PEAK_STEP = 1e-6
_STENCIL = np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [1, -1], [-1, 1], [-1, -1]],
                    dtype=float)
_PEAK_ITERATIONS = 20
_RESOLVED_NODES = 9


#: the default promise of the time-uniform set (:class:`GridPosterior`'s ``coverage``, and
#: ``AmbiguityConfig.coverage``'s default)
DEFAULT_COVERAGE = 0.9


class GridPosterior:
    """Posterior of ``theta`` on an adaptive grid, and the time-uniform ambiguity set ``A_k``.

    Args:
        model: the public model (dynamics, ``noise_std > 0``, the prior box ``Theta``).
        coverage: the promise of ``A_k``: ``P(theta* in A_k for all k) >= coverage``, in (0, 1)
            (Ville's inequality).
        n_nodes: nodes per axis (odd, >= 9; the quadrature check uses every second node).
        bulk: nodes within ``bulk`` nats of the peak log-likelihood define the box.
        max_regrids: box moves per update at most.
    """

    def __init__(self, model: CartPoleModel, *, coverage: float = DEFAULT_COVERAGE,
                 n_nodes: int = 33,
                 bulk: float = 12.0, max_regrids: int = 4) -> None:
        if not isinstance(model, CartPoleModel):
            raise ValueError(f"model must be a riskmpc.envs.CartPoleModel, got {type(model).__name__}")
        if model.noise_std == 0.0:
            raise ValueError("model.noise_std is 0: the likelihood is a Dirac; the grid "
                             "posterior needs noise_std > 0")
        if not 0.0 < coverage < 1.0:
            raise ValueError(f"coverage must lie in (0, 1), got {coverage!r}")
        if int(n_nodes) != n_nodes or n_nodes < 9 or n_nodes % 2 == 0:
            raise ValueError(f"n_nodes must be an odd integer >= 9, got {n_nodes!r}")
        if not (math.isfinite(bulk) and bulk > 0.0):
            raise ValueError(f"bulk must be a positive number of nats, got {bulk!r}")
        if int(max_regrids) != max_regrids or max_regrids < 0:
            raise ValueError(f"max_regrids must be an integer >= 0, got {max_regrids!r}")
        self.model, self.coverage = model, float(coverage)
        self.n_nodes, self.bulk, self.max_regrids = int(n_nodes), float(bulk), int(max_regrids)
        self._threshold = math.log(1.0 - self.coverage)
        self._params = kernels.move_params(model, 1.0, np.zeros(2))
        self._low, self._high = model.prior_low, model.prior_high
        self._min_width = 1e-9 * (self._high - self._low)
        self._log_volume = math.log(float(np.prod(self._high - self._low)))
        n = self.n_nodes  # the log quadrature weights per unit cell, on all and every second node
        trap = np.ones(n)
        trap[[0, -1]] = 0.5
        coarse = np.zeros(n)
        coarse[::2] = 1.0
        coarse[[0, -1]] = 0.5
        self._log_trapezoid = _log(np.outer(trap, trap).ravel())
        self._log_coarse = _log(np.outer(coarse, coarse).ravel())
        self.reset()

    # --- state -------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget every transition: the grid covers ``Theta``, ``A_0 = Theta``."""
        self._transitions = np.empty((64, 9))
        self._log_z = np.empty(64)
        self.n_updates = 0
        self.n_regrids = 0
        self.quadrature_gap = 0.0
        self._peak: NDArray[np.float64] | None = None
        self._peak_value = -np.inf
        self._set_grid(self._low.copy(), self._high.copy())
        self._box = BoxRegion(self._low, self._high, self.coverage)

    def _set_grid(self, low: NDArray[np.float64], high: NDArray[np.float64]) -> None:
        """Nodes over ``[low, high]``, their log-likelihood and slack replayed from scratch."""
        n = self.n_nodes
        self.box_low, self.box_high = low, high
        a, b = np.linspace(low[0], high[0], n), np.linspace(low[1], high[1], n)
        self._m, self._l = np.repeat(a, n), np.tile(b, n)
        self._spacing = (high - low) / (n - 1)
        k = self.n_updates
        self._log_lik, self._slack = np.zeros(n * n), np.full(n * n, np.inf)
        if k:
            kernels.accumulate_loglik(self._params, self._m, self._l, self._transitions[:k],
                                      self._log_z[:k], self._log_lik, self._slack)
        cell = math.log(max(float(np.prod(self._spacing)), 1e-300))
        self._log_w = self._log_trapezoid + cell
        self._log_w2 = self._log_coarse + cell + math.log(4.0)

    # --- updates -------------------------------------------------------------------------
    def update(self, x_prev: ArrayLike, u_prev: float, x: ArrayLike) -> None:
        """Assimilate the transition ``x_prev --u_prev--> x`` (states ``(4,)`` [m, m/s,
        rad, rad/s], force [N]); afterwards ``A_k`` and the posterior are those of step k."""
        before, after = np.asarray(x_prev, dtype=float), np.asarray(x, dtype=float)
        values = ([*before.tolist(), float(u_prev), *after.tolist()]
                  if before.shape == after.shape == (4,) else [])
        if not values or not all(map(math.isfinite, values)):
            raise ValueError("x_prev and x must be 4 finite numbers each and u_prev finite")
        row = np.array(values)
        k = self.n_updates
        if k == self._transitions.shape[0]:
            self._transitions = np.vstack([self._transitions, np.empty_like(self._transitions)])
            self._log_z = np.concatenate([self._log_z, np.empty_like(self._log_z)])
        self._transitions[k] = row
        self._log_z[k] = -np.inf
        self.n_updates = k + 1  # a regrid below replays this transition too
        resolved, best, summary = kernels.grid_step(
            self._params, self._m, self._l, row, _NO_Z, self._log_lik, self._slack, self._log_w,
            self._log_w2, self.bulk, self._threshold, self._log_volume, _RESOLVED_NODES)
        if resolved:  # the nodes resolve the peak (summary: without one)
            self._peak, self._peak_value = None, -np.inf
        else:
            self._find_peak(best)
            summary = self._summary()
        for _ in range(self.max_regrids):
            box = self._next_box(summary[2])
            if box is None:
                break
            self._set_grid(*box)
            self.n_regrids += 1
            summary = self._summary()
        log_z, self.quadrature_gap, _, _, set_box, n_set, _ = summary
        self._log_z[k] = log_z
        np.minimum(self._slack, self._log_lik - log_z, out=self._slack)
        if n_set:  # else no node is left (an under-resolved set): keep A_{k-1}
            self._update_box(set_box)

    def _find_peak(self, best: int) -> None:
        """The maximiser of ``log L_k`` over ``Theta``, between the nodes: damped Newton
        steps on a 9-point finite-difference stencil (in coordinates scaled to ``Theta``),
        from the best node and from the previous peak. With a wide prior and a few sharp
        transitions the likelihood is a ridge far narrower than the node spacing; without
        the peak the grid would zoom onto the nodes nearest the ridge, wherever that is.
        Called while fewer than ``_RESOLVED_NODES`` nodes lie within ``bulk`` of the best
        one, node ``best`` (:func:`kernels.grid_step`): else the grid resolves the peak."""
        width = self._high - self._low
        starts = [np.array([self._m[best], self._l[best]])]
        if self._peak is not None:
            starts.append(self._peak)
        found = [self._climb((x - self._low) / width, width) for x in starts]
        z, value = max(found, key=lambda item: item[1])
        self._peak, self._peak_value = self._low + z * width, value

    def _climb(self, z: NDArray[np.float64], width: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
        """``(z, log L)`` after damped Newton ascent from ``z (2,)`` (scaled coordinates in
        [0, 1]^2), within ``Theta``."""
        h = _PEAK_STEP
        value = float(self._loglik_at(self._low + z * width)[0])
        damping = 0.0
        for _ in range(_PEAK_ITERATIONS):
            probe = z + h * _STENCIL
            f = self._loglik_at(self._low + probe * width)
            grad = np.array([f[1] - f[2], f[3] - f[4]]) / (2.0 * h)
            hess = np.array([[f[1] + f[2] - 2.0 * f[0], 0.0], [0.0, f[3] + f[4] - 2.0 * f[0]]]) / h ** 2
            hess[0, 1] = hess[1, 0] = (f[5] - f[6] - f[7] + f[8]) / (4.0 * h * h)
            if not (np.all(np.isfinite(grad)) and np.all(np.isfinite(hess))):
                break
            scale = max(float(np.max(np.abs(np.diag(hess)))), 1e-12)
            moved = False
            for _ in range(8):  # raise the damping until the step goes uphill
                step = _solve2(-hess + (damping + 1e-9) * scale * np.eye(2), grad)
                trial = np.clip(z + step, 0.0, 1.0)
                new = float(self._loglik_at(self._low + trial * width)[0])
                if new > value:
                    moved = np.max(np.abs(trial - z)) > 1e-12
                    z, value, damping = trial, new, damping / 4.0
                    break
                damping = max(4.0 * damping, 1e-3)
            if not moved:
                break
        return z, value

    def _loglik_at(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """``log L_k`` at ``points (P, 2)``, replayed."""
        points = np.atleast_2d(points)
        log_lik, slack = np.zeros(len(points)), np.full(len(points), np.inf)
        kernels.accumulate_loglik(self._params, np.ascontiguousarray(points[:, 0]),
                                  np.ascontiguousarray(points[:, 1]),
                                  self._transitions[:self.n_updates],
                                  np.full(self.n_updates, -np.inf), log_lik, slack)
        return log_lik

    def _summary(self) -> tuple:
        peak = self._peak_value if self._peak is not None else -np.inf
        summary = kernels.grid_summary(self._m, self._l, self._log_lik, self._slack, self._log_w,
                                       self._log_w2, self.bulk, self._threshold, self._log_volume,
                                       peak)
        if self._peak is not None and summary[6] < peak - self.bulk:
            # no node near the peak: the grid must go to it (the nodes that matter, with it)
            seen = summary[2]
            seen[:2] = np.minimum(seen[:2], self._peak)
            seen[2:] = np.maximum(seen[2:], self._peak)
        return summary

    def _next_box(self, seen: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """The box the grid should move to, or None when it fits; ``seen = [m_lo, l_lo,
        m_hi, l_hi]`` bounds the nodes that matter (:func:`kernels.grid_summary`)."""
        low, high, moved = [0.0, 0.0], [0.0, 0.0], False
        for d in range(2):
            lo, hi = float(self.box_low[d]), float(self.box_high[d])
            p_lo, p_hi, h = float(self._low[d]), float(self._high[d]), float(self._spacing[d])
            width, floor = hi - lo, float(self._min_width[d])
            new_lo, new_hi = max(float(seen[d]) - h, p_lo), min(float(seen[d + 2]) + h, p_hi)
            if seen[d] <= lo and lo > p_lo:  # what matters reaches an inner edge: grow there
                new_lo, moved = max(lo - 0.5 * width, p_lo), True
            if seen[d + 2] >= hi and hi < p_hi:
                new_hi, moved = min(hi + 0.5 * width, p_hi), True
            if new_hi - new_lo < floor:  # one node left: keep a minimal width around it
                new_lo = max(min(new_lo, p_hi - floor), p_lo)
                new_hi = min(new_lo + floor, p_hi)
            moved |= new_hi - new_lo < 0.5 * width and width > 2.0 * floor
            low[d], high[d] = new_lo, new_hi
        return (np.array(low), np.array(high)) if moved else None

    def _update_box(self, set_box: NDArray[np.float64]) -> None:
        """``A_k``'s planning box from the bounding box ``set_box`` of its nodes.

        While those nodes reach an edge of the grid that is not an edge of ``Theta``, the
        set may go on beyond the grid, on any axis (a curved likelihood ridge leaves the
        grid through one edge and drifts along the other axis): the box then stays the
        previous one, which holds ``A_{k-1}``, a superset of ``A_k``. Otherwise each side
        is the outermost node of ``A_k`` padded by one node spacing, intersected with the
        previous box (``A_k`` is a subset of ``A_{k-1}``), unless a node of ``A_k`` lies
        outside it: then the previous box missed part of ``A_{k-1}`` (its set was
        narrower than the node spacing of that grid) and the new box replaces it."""
        sb, sp = set_box.tolist(), self._spacing.tolist()  # 2-vectors: Python floats are
        grid_low, grid_high = self.box_low.tolist(), self.box_high.tolist()  # cheaper
        prior_low, prior_high = self._low.tolist(), self._high.tolist()
        for d in range(2):
            if ((sb[d] <= grid_low[d] + 0.5 * sp[d] and grid_low[d] > prior_low[d])
                    or (sb[d + 2] >= grid_high[d] - 0.5 * sp[d] and grid_high[d] < prior_high[d])):
                return
        low = [max(sb[d] - sp[d], prior_low[d]) for d in range(2)]
        high = [min(sb[d + 2] + sp[d], prior_high[d]) for d in range(2)]
        box_low, box_high = self._box.low.tolist(), self._box.high.tolist()
        if all(sb[d] >= box_low[d] and sb[d + 2] <= box_high[d] for d in range(2)):
            low = [max(low[d], box_low[d]) for d in range(2)]
            high = [min(high[d], box_high[d]) for d in range(2)]
        if low[0] <= high[0] and low[1] <= high[1]:
            self._box = BoxRegion._from_box(np.array([low, high]), self.coverage)

    # --- the ambiguity set ---------------------------------------------------------------
    def ambiguity_box(self) -> BoxRegion:
        """The box the planner uses for ``A_k`` (see the module docstring); nested in k."""
        return self._box

    def contains(self, theta: ArrayLike) -> NDArray[np.bool_]:
        """Whether each ``theta (..., 2)`` [kg, m] lies in ``A_k``, evaluated exactly by
        replaying every transition (points outside ``Theta`` are never in it)."""
        theta = np.asarray(theta, dtype=float)
        slack = self.slack(theta)
        inside = np.all((theta >= self._low) & (theta <= self._high), axis=-1)
        return inside & (slack >= self._threshold)

    def slack(self, theta: ArrayLike) -> NDArray[np.float64]:
        """``min_{j<=k} (log L_j(theta) - log Z_j)`` at each ``theta (..., 2)``; ``+inf`` at k = 0."""
        return self._replay(theta, self._log_z[:self.n_updates])[1]

    def log_likelihood(self, theta: ArrayLike) -> NDArray[np.float64]:
        """``log L_k(theta)`` (without the Gaussian's constant) at each ``theta (..., 2)``."""
        return self._replay(theta, np.full(self.n_updates, -np.inf))[0]

    def _replay(self, theta: ArrayLike,
                log_z: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(log L_k, slack)`` at ``theta (..., 2)`` from every stored transition."""
        theta = np.asarray(theta, dtype=float)
        flat = theta.reshape(-1, 2)
        log_lik, slack = np.zeros(len(flat)), np.full(len(flat), np.inf)
        kernels.accumulate_loglik(self._params, np.ascontiguousarray(flat[:, 0]),
                                  np.ascontiguousarray(flat[:, 1]), self._transitions[:self.n_updates],
                                  log_z, log_lik, slack)
        return log_lik.reshape(theta.shape[:-1]), slack.reshape(theta.shape[:-1])

    @property
    def log_marginal(self) -> float:
        """``log Z_k`` of the last update (0 before any)."""
        return float(self._log_z[self.n_updates - 1]) if self.n_updates else 0.0

    # --- the posterior -------------------------------------------------------------------
    @property
    def nodes(self) -> NDArray[np.float64]:
        """The grid's nodes ``(n^2, 2)`` [kg, m]."""
        return np.column_stack([self._m, self._l])

    @property
    def weights(self) -> NDArray[np.float64]:
        """Posterior mass of each node ``(n^2,)`` (trapezoidal weights), summing to 1."""
        a = self._log_lik + self._log_w
        log_w, w = np.empty_like(a), np.empty_like(a)
        kernels.normalise(a, np.zeros_like(a), 0.0, log_w, w)
        return w

    def mean(self) -> NDArray[np.float64]:
        """Posterior mean ``(2,)`` [kg, m]."""
        return kernels.weighted_moments(self.nodes, self.weights)[0]

    def covariance(self) -> NDArray[np.float64]:
        """Posterior covariance ``(2, 2)``."""
        return kernels.weighted_moments(self.nodes, self.weights)[1]

    def mass(self, low: ArrayLike, high: ArrayLike) -> float:
        """Posterior mass of the closed box ``[low, high]`` (nodes inside it)."""
        nodes = self.nodes
        inside = np.all((nodes >= np.asarray(low)) & (nodes <= np.asarray(high)), axis=1)
        return float(self.weights[inside].sum())


def _solve2(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """``a^-1 b`` for ``a (2, 2)`` by Cramer's rule (no LAPACK: the same on every CPU)."""
    det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    return np.array([a[1, 1] * b[0] - a[0, 1] * b[1], a[0, 0] * b[1] - a[1, 0] * b[0]]) / det


def _log(values: NDArray[np.float64]) -> NDArray[np.float64]:
    """``log`` of each entry (``-inf`` for 0) by libm's scalar ``log``, not NumPy's
    CPU-dispatched loop."""
    return np.array([math.log(v) if v > 0.0 else -math.inf for v in values.tolist()])
