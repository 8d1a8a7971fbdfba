"""The six MPC agents: one strategy each for the parameter scenarios and their aggregation.

| agent         | scenarios (S)                                      | aggregation            |
|---------------|----------------------------------------------------|------------------------|
| `nominal`     | the posterior mean (1)                             | the cost               |
| `tube`        | ``n_scenarios`` points of the fixed prior box      | smooth max             |
| `stochastic`  | ``n_scenarios`` posterior draws                    | mean                   |
| `risk-averse` | ``n_scenarios`` points of the ambiguity set A_k    | smooth max (eq. 16)    |
| `cvar`        | ``n_scenarios`` posterior draws                    | smooth CVaR_alpha      |
| `oracle`      | the true theta (1), given as ``params=(m, l)``     | the cost               |

Smooth max and CVaR: see :mod:`riskmpc.agents.mpc.aggregation` (log-sum-exp with
``max <= smax <= max + tau log S``; softplus CVaR within ``tau log 2 / alpha``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from numpy.typing import NDArray

from riskmpc.agents.mpc.agent import MPCAgent
from riskmpc.agents.mpc.aggregation import Aggregator
from riskmpc.agents.mpc.lqr import discrete_lqr
from riskmpc.envs.model import CartPoleModel, CartPoleParams

_ONE = np.ones(1)


class NominalMPC(MPCAgent):
    """Certainty-equivalent MPC on the posterior mean (paper Section 7, "Nominal MPC")."""

    name = "nominal"

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        return self.filter.mean()[None, :], Aggregator("mean", _ONE)


class TubeMPC(MPCAgent):
    """Worst case over a fixed tube: ``n_scenarios`` points of the prior box (it does not
    learn; its filter runs only so that its estimation error is reported). ``radius`` in
    :meth:`diagnostics` is the tube's."""

    name = "tube"

    def _reset(self, observation: NDArray[np.float64], seed: int | None) -> None:
        super()._reset(observation, seed)
        from riskmpc.agents.estimation import BoxRegion

        self.tube = BoxRegion(self.model.prior_low, self.model.prior_high)
        self._tube_points = np.asarray(self.tube.scenarios(self.config.n_scenarios), dtype=float)
        self._tube_lqr = self._lqr.lookup(self._tube_points) if self._lqr is not None else None

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        points = self._tube_points
        return points, Aggregator("max", np.full(len(points), 1.0 / len(points)),
                                  smoothing=self.config.smoothing)

    def _lqr_terms(self, thetas: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self._tube_lqr

    def _region_diagnostics(self) -> dict[str, Any]:
        out = super()._region_diagnostics()
        out["radius"] = float(self.tube.radius)
        return out


class _PosteriorDraws(MPCAgent):
    """``n_scenarios`` particles drawn from the posterior every step."""

    def _draws(self) -> NDArray[np.float64]:
        return np.asarray(self.filter.sample(self.config.n_scenarios, self.rng), dtype=float)


class StochasticMPC(_PosteriorDraws):
    """Risk-neutral MPC: the expected cost over ``n_scenarios`` posterior draws."""

    name = "stochastic"

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        draws = self._draws()
        return draws, Aggregator("mean", np.full(len(draws), 1.0 / len(draws)))


class CVaRMPC(_PosteriorDraws):
    """CVaR_alpha of the cost over ``n_scenarios`` posterior draws (a coherent risk measure
    of the paper's framework, Section 3)."""

    name = "cvar"

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        draws = self._draws()
        return draws, Aggregator("cvar", np.full(len(draws), 1.0 / len(draws)),
                                 smoothing=self.config.smoothing, alpha=self.config.alpha)


class RiskAverseMPC(MPCAgent):
    """Bayesian risk-averse MPC (paper Algorithm 1): the worst case over ``n_scenarios``
    points of the forward-shrinking ambiguity set A_k (eq. 14) at credible level ``level``;
    ``radius`` in :meth:`diagnostics` is eps_k of A_k, ``credible_region`` is C_k."""

    name = "risk-averse"

    def _reset(self, observation: NDArray[np.float64], seed: int | None) -> None:
        super()._reset(observation, seed)
        from riskmpc.agents.estimation import AmbiguitySet

        c = self.config
        self.ambiguity = AmbiguitySet(c.level, c.region, c.n_scenarios,
                                      support=(self.model.prior_low, self.model.prior_high))

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        self.ambiguity.update(self.filter.particles, self.filter.weights)
        points = self.ambiguity.scenarios().copy()  # the kernels take writeable arrays
        return points, Aggregator("max", np.full(len(points), 1.0 / len(points)),
                                  smoothing=self.config.smoothing)

    def _region_diagnostics(self) -> dict[str, Any]:
        region = self.ambiguity.candidate or self.ambiguity.region
        return {"credible_region": region, "radius": float(self.ambiguity.radius),
                "ambiguity_set": self.ambiguity.region}


class OracleMPC(MPCAgent):
    """MPC that knows theta (``params=(m, l)``): the reference for regret, never a baseline.

    Its LQR terms are solved exactly for its theta (no table), so it also works outside
    the prior box.
    """

    name = "oracle"
    requires_true_params = True
    uses_filter = False

    @dataclasses.dataclass(frozen=True)
    class Config(MPCAgent.Config):
        """:class:`MPCAgent.Config` plus ``params``: the true ``(m [kg], l [m])`` (required)."""

        params: Any = None

        def __post_init__(self) -> None:
            super().__post_init__()
            if self.params is None:
                raise ValueError("the oracle needs the true parameters: "
                                 "make_agent('oracle', model, params=(m, l))")
            params = self.params if isinstance(self.params, CartPoleParams) else CartPoleParams(*self.params)
            object.__setattr__(self, "params", params)

    def __init__(self, model: CartPoleModel, **config: Any) -> None:
        super().__init__(model, **config)
        self._theta = self.config.params.as_array()[None, :]
        p, k = discrete_lqr(self.model, self._theta[0])
        self._exact_lqr = (p[None], k[None])

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        return self._theta, Aggregator("mean", _ONE)

    def _lqr_terms(self, thetas: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self._exact_lqr

    def diagnostics(self) -> dict[str, Any]:
        """As :meth:`MPCAgent.diagnostics`, with ``estimate`` = the known theta."""
        return {**super().diagnostics(), "estimate": self._theta[0].copy()}
