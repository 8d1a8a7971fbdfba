"""How the planning costs ``J_s`` of the parameter scenarios become one objective.

Each aggregator maps scenario costs ``J (S,)`` and their gradients ``G (S, N)`` to the
objective value and its gradient. Non-smooth risk measures are smoothed soundly, with the
temperature ``tau = smoothing * mean_s |J_s(warm start)|`` [cost units] fixed for the
whole solve by :meth:`Aggregator.calibrated` (so the objective is one smooth function
during the solve, and the sub-optimal comparison of paper eq. 16 is exact):

- ``mean``: ``sum_s w_s J_s`` (expectation over weighted scenarios; nominal, oracle and
  stochastic use it with S = 1 or with K equally weighted posterior draws).
- ``max``: log-sum-exp smooth max ``tau * log sum_s exp(J_s / tau)``; for any ``J``,
  ``max_s J_s <= smax <= max_s J_s + tau * log S`` (worst case over the scenarios of the
  ambiguity set or the tube, paper eq. 11).
- ``cvar``: ``CVaR_alpha(J) = min_t t + E[(J - t)_+] / alpha`` (paper Section 3) with
  ``(z)_+`` replaced by ``tau * softplus(z / tau)``; ``t`` is one extra decision variable,
  and ``CVaR <= min_t objective <= CVaR + tau * log(2) / alpha``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy.special import expit, logsumexp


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
        if self.kind == "mean":
            return float(self.weights @ costs), self.weights @ grads
        if self.kind == "max":
            z = costs / self.tau
            value = self.tau * logsumexp(z)
            return float(value), np.exp(z - value / self.tau) @ grads
        t = float(extra[0])
        z = (costs - t) / self.tau
        soft = self.tau * np.logaddexp(0.0, z)
        sig = self.weights * expit(z) / self.alpha
        value = t + float(self.weights @ soft) / self.alpha
        return value, np.append(sig @ grads, 1.0 - sig.sum())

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
