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
  ``(z)_+`` replaced by ``tau * softplus(z / tau)``, so ``CVaR <= objective <= CVaR +
  tau * log(2) / alpha``. The minimum over ``t`` is taken exactly inside every evaluation
  (bisection on the strictly convex ``t``-problem, to floating-point resolution), so the
  plan is the only decision variable; by the envelope theorem the gradient is that of the
  objective at the optimal ``t``. (Optimising ``t`` jointly with the plan, as before,
  left the few iterations of the sub-optimal policy to a variable in cost units beside
  forces in newtons: near upright the CVaR agent chattered and dropped the short heavy
  pole of the ``outside`` preset; 5 of 6 episodes against 0 of 6 with 15 iterations.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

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

    Raises:
        ValueError: an unknown ``kind`` or ``alpha`` outside (0, 1] for "cvar".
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
        """This aggregator with ``tau`` fixed from the warm start's costs ``(S,)``
        (:func:`temperature`)."""
        return replace(self, tau=temperature(np.asarray(costs, dtype=np.float64), self.smoothing))

    def __call__(self, costs: NDArray[np.float64],
                 grads: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        """Objective and its gradient ``(N,)`` w.r.t. the plan, from the scenario costs
        ``costs (S,)`` and their gradients ``grads (S, N)``."""
        return aggregate(self.code, costs, grads, self.weights, self.tau, self.alpha)

    @property
    def code(self) -> int:
        """The compiled code of ``kind`` (:func:`aggregate`'s first argument)."""
        return _KINDS[self.kind]


@jit
def temperature(costs, smoothing):
    """``tau = smoothing * max(mean_s |J_s|, 1e-9)`` [cost units] from the warm start's
    costs ``(S,)`` (summed in order); ``smoothing`` alone if a cost is not finite."""
    total = 0.0
    for s in range(costs.shape[0]):
        if not math.isfinite(costs[s]):
            return smoothing
        total += abs(costs[s])
    return smoothing * max(total / costs.shape[0], 1e-9)


@jit
def _sigmoid(z):
    return 1.0 / (1.0 + math.exp(-z)) if z > -700.0 else 0.0


@jit
def cvar_threshold(costs, weights, tau, alpha):
    """The ``t`` that minimises ``t + sum_s w_s tau softplus((J_s - t) / tau) / alpha``
    over ``costs J (S,)`` [cost units]: the root of ``sum_s w_s sigmoid((J_s - t) / tau) =
    alpha`` (the left side decreases in ``t``), bisected to floating-point resolution in
    ``[min J - 40 tau, max J + 40 tau]``."""
    lo, hi = costs.min() - 40.0 * tau, costs.max() + 40.0 * tau
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        tail = 0.0
        for s in range(len(costs)):
            tail += weights[s] * _sigmoid((costs[s] - mid) / tau)
        if tail > alpha:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@jit
def aggregate(kind, costs, grads, weights, tau, alpha):
    """Compiled :meth:`Aggregator.__call__` (``kind``: :attr:`Aggregator.code`): value and
    gradient ``(N,)``."""
    n_scen, n = grads.shape
    grad = np.zeros(n)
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
    else:  # the envelope theorem: d/dt of the objective vanishes at the optimal t
        t = cvar_threshold(costs, weights, tau, alpha)
        value = t
        for s in range(n_scen):
            z = (costs[s] - t) / tau
            soft = z + math.log1p(math.exp(-z)) if z > 0 else math.log1p(math.exp(z))
            value += weights[s] * tau * soft / alpha
            coef[s] = weights[s] * _sigmoid(z) / alpha
    for s in range(n_scen):
        for i in range(n):
            grad[i] += coef[s] * grads[s, i]
    return value, grad
