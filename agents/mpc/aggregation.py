"""How the planning costs ``J_s`` of the parameter scenarios become one objective.

Each aggregator maps scenario costs ``J (S,)`` and their gradients ``G (S, N)`` to the
objective value and its gradient. Non-smooth risk measures are smoothed soundly, with the
temperature ``tau = smoothing * mean_s |J_s(warm start)|`` [cost units] fixed for the
whole solve by :meth:`Aggregator.calibrated` (so the objective is one smooth function
during the solve, and the sub-optimal comparison of paper eq. 20 is exact):

- ``mean``: ``sum_s w_s J_s`` (expectation over weighted scenarios; nominal, oracle and
  stochastic use it with S = 1 or with K equally weighted posterior draws).
- ``max``: log-sum-exp smooth max ``tau * log sum_s exp(J_s / tau)``; for any ``J``,
  ``max_s J_s <= smax <= max_s J_s + tau * log S`` (worst case over the scenarios of the
  ambiguity set or the tube, paper eq. 16).
- ``cvar``: ``CVaR_alpha(J) = min_t t + E[(J - t)_+] / alpha`` (paper Section 3) with
  ``(z)_+`` replaced by ``tau * softplus(z / tau)``; ``t`` is one extra decision variable,
  and ``CVaR <= min_t objective <= CVaR + tau * log(2) / alpha``.
"""

from __future__ import annotations

import math

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy.special import expit

from riskmpc.jit import jit

_KINDS = {"mean": 0, "max": 1, "cvar": 2}


@dataclass(frozen=True)
class Aggregator:
    """One risk measure over scenarios with weights ``w (S,)`` (summing to 1).

    Attributes:
        kind: "mean", "max" or "cvar".
        weights: (S,) scenario probabilities (ignored by "max").
        smoothing: relative temperature (> 0) for "max" and "cvar".
        alpha: CVaR tail fraction in (0, 1] ("cvar" only).
        tau: the absolute temperature [cost units], set by :meth:`calibrated`.
    """

    kind: str
    weights: NDArray[np.float64]
    smoothing: float = 0.01
    alpha: float = 1.0
    tau: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"Aggregator kind must be one of {tuple(_KINDS)}, got {self.kind!r}")
        if self.kind == "cvar" and not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"CVaR alpha must lie in (0, 1], got {self.alpha!r}")

    def calibrated(self, costs: NDArray[np.float64]) -> Aggregator:
        """This aggregator with ``tau`` fixed from the warm start's costs ``(S,)``."""
        scale = float(np.mean(np.abs(costs))) if np.all(np.isfinite(costs)) else 1.0
        return replace(self, tau=self.smoothing * max(scale, 1e-9))

    @property
    def n_extra(self) -> int:
        """Number of extra decision variables appended to the plan (``t`` for CVaR)."""
        return 1 if self.kind == "cvar" else 0

    def __call__(self, costs: NDArray[np.float64], grads: NDArray[np.float64],
                 extra: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        """Objective and its gradient w.r.t. ``[u (N,), extra]``; ``grads: (S, N)``."""
        t = float(extra[0]) if self.kind == "cvar" else 0.0
        return _aggregate(_KINDS[self.kind], costs, grads, self.weights, self.tau, self.alpha, t)

    def initial_extra(self, costs: NDArray[np.float64]) -> NDArray[np.float64]:
        """The extra variables that minimise the objective for fixed ``costs (S,)``."""
        if self.kind != "cvar":
            return np.empty(0)
        # d/dt = 1 - sum_s w_s sigmoid((J_s - t)/tau) / alpha is increasing in t: bisect
        lo, hi = costs.min() - 40.0 * self.tau, costs.max() + 40.0 * self.tau
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if self.weights @ expit((costs - mid) / self.tau) > self.alpha:
                lo = mid
            else:
                hi = mid
        return np.array([0.5 * (lo + hi)])


@jit
def _aggregate(kind, costs, grads, weights, tau, alpha, t):
    """Compiled :meth:`Aggregator.__call__`: value and gradient ``(N + n_extra,)``."""
    n_scen, n = grads.shape
    grad = np.zeros(n + (1 if kind == 2 else 0))
    coef = np.empty(n_scen)
    if kind == 0:
        value = 0.0
        for s in range(n_scen):
            value += weights[s] * costs[s]
            coef[s] = weights[s]
    elif kind == 1:
        top = costs.max()
        total = 0.0
        for s in range(n_scen):
            coef[s] = math.exp((costs[s] - top) / tau)
            total += coef[s]
        value = top + tau * math.log(total)
        for s in range(n_scen):
            coef[s] /= total
    else:
        value = t
        dt = 1.0
        for s in range(n_scen):
            z = (costs[s] - t) / tau
            soft = z + math.log1p(math.exp(-z)) if z > 0 else math.log1p(math.exp(z))
            sig = 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0
            value += weights[s] * tau * soft / alpha
            coef[s] = weights[s] * sig / alpha
            dt -= coef[s]
        grad[n] = dt
    for s in range(n_scen):
        for i in range(n):
            grad[i] += coef[s] * grads[s, i]
    return value, grad
