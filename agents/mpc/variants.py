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
import functools
from typing import Any

import numpy as np
from numpy.typing import NDArray

from riskmpc.agents.config import ConfigSection, check_choice, check_int, check_number
from riskmpc.agents.diagnostics import AgentTraits, Diagnostics
from riskmpc.agents.estimation.estimator import AmbiguityConfig, Estimator, FilterConfig
from riskmpc.agents.estimation.regions import BoxRegion
from riskmpc.agents.mpc import kernels
from riskmpc.agents.mpc.agent import MPCAgent, PlanningConfig, ScenarioConfig, SmoothingConfig, SolverConfig
from riskmpc.agents.mpc.aggregation import Aggregator
from riskmpc.agents.mpc.lqr import discrete_lqr
from riskmpc.agents.mpc.solver import Planner
from riskmpc.envs.model import CartPoleModel, CartPoleParams, ParamSchedule

_ONE = np.ones(1)
#: what risk-averse hedges over A_k (see :class:`RiskAverseMPC`)
HEDGES = ("paper", "constraints")
#: the candidate points of A_k for ``constraint_scenarios``: its 5 x 5 grid
CONSTRAINT_CANDIDATES = 25


class NominalMPC(MPCAgent):
    """Certainty-equivalent MPC on the posterior mean (paper Section 7, "Nominal MPC")."""

    name = "nominal"

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        return self.estimates.mean()[None, :], Aggregator("mean", _ONE)


class TubeMPC(MPCAgent):
    """Worst case over a fixed tube: ``n_scenarios`` points of the prior box (it does not
    learn; its filter runs only so that its estimation error is reported). ``radius`` in
    :meth:`diagnostics` is the tube's."""

    name = "tube"
    learns = False

    @dataclasses.dataclass(frozen=True)
    class Config(PlanningConfig, SolverConfig, FilterConfig, ScenarioConfig, SmoothingConfig):
        """The planner's, the filter's (for the reported estimate), ``n_scenarios`` and
        ``smoothing`` keys; no misspecification test (it does not learn)."""

    def _reset(self, observation: NDArray[np.float64], seed: int | None) -> None:
        super()._reset(observation, seed)
        self.tube = BoxRegion(self.model.prior_low, self.model.prior_high)
        self._tube_points = np.asarray(self.tube.scenarios(self.config.n_scenarios), dtype=float)
        self._tube_lqr = self._lqr.lookup(self._tube_points) if self._lqr is not None else None

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        points = self._tube_points
        return points, Aggregator("max", np.full(len(points), 1.0 / len(points)),
                                  smoothing=self.config.smoothing)

    def _lqr_terms(self, thetas: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        assert self._tube_lqr is not None, "planning with the LQR terminal cost builds the table"
        return self._tube_lqr

    def diagnostics(self) -> Diagnostics:
        out = super().diagnostics()
        if "radius" in out:
            out["radius"] = float(self.tube.radius)
        return out


class StochasticMPC(MPCAgent):
    """Risk-neutral MPC: the expected cost over ``n_scenarios`` posterior draws."""

    name = "stochastic"

    @dataclasses.dataclass(frozen=True)
    class Config(MPCAgent.Config, ScenarioConfig):
        """Nominal's keys and ``n_scenarios`` (the mean needs no smoothing)."""

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        draws = self.estimates.sample(self.config.n_scenarios)
        return draws, Aggregator("mean", np.full(len(draws), 1.0 / len(draws)))


@dataclasses.dataclass(frozen=True)
class CVaRConfig(ConfigSection):
    """``alpha``: the CVaR tail fraction in (0, 1]."""

    alpha: float = 0.2

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number(self, "alpha", 0.0, 1.0, open_low=True)


class CVaRMPC(MPCAgent):
    """CVaR_alpha of the cost over ``n_scenarios`` posterior draws (a coherent risk measure
    of the paper's framework, Section 3)."""

    name = "cvar"

    @dataclasses.dataclass(frozen=True)
    class Config(MPCAgent.Config, ScenarioConfig, SmoothingConfig, CVaRConfig):
        """Nominal's keys, ``n_scenarios``, ``smoothing`` and ``alpha``."""

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        draws = self.estimates.sample(self.config.n_scenarios)
        return draws, Aggregator("cvar", np.full(len(draws), 1.0 / len(draws)),
                                 smoothing=self.config.smoothing, alpha=self.config.alpha)


@dataclasses.dataclass(frozen=True)
class HedgeConfig(ConfigSection):
    """What risk-averse hedges over A_k and how its constraints are kept (see
    :class:`RiskAverseMPC`).

    Attributes:
        hedge: "constraints" (robust constraints, the cost at the posterior mean) or
            "paper" (the smooth worst case of cost and constraints together, eq. 16).
        track_backoff: [m] tightening of the track at the support's full radius, scaled
            by eps_k / eps_0 (0: none).
        constraint_scenarios: points of A_k's 5 x 5 grid added for the constraints (0: none).
    """

    hedge: str = "constraints"
    track_backoff: float = 0.0
    constraint_scenarios: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choice(self, "hedge", HEDGES)
        check_number(self, "track_backoff", 0.0, 1e3, open_high=True)
        check_int(self, "constraint_scenarios", 0, CONSTRAINT_CANDIDATES)


class RiskAverseMPC(MPCAgent):
    """Bayesian risk-averse MPC (paper Algorithm 1): plans over ``n_scenarios`` points
    (corners and centre) of the ambiguity set A_k.

    ``rule`` says how its estimator builds A_k (A_0 = the prior box for every rule;
    :class:`~riskmpc.agents.estimation.estimator.AmbiguityConfig`):

    - ``"confidence-sequence"`` (default): the time-uniform set
      ``A_k = A_{k-1} ∩ {theta : pi_k(theta) >= (1 - coverage) pi_0(theta)}`` on the exact
      grid likelihood (:class:`~riskmpc.agents.estimation.GridPosterior`, ``grid_nodes``
      per axis), which holds theta* at every step at once with probability >= ``coverage``;
    - ``"paper"``: eq. 14 on the particle filter's level-``credible_level`` regions;
    - ``"intersect"``: eq. 14, restricting a C_k that sticks out of A_{k-1} to it.

    ``hedge`` says what is hedged over the scenarios of A_k:

    - ``"paper"``: the worst case (smooth max) of each scenario's cost *and* soft-constraint
      penalty together (paper eq. 16);
    - ``"constraints"``: robust constraints with an expected cost: the objective is the
      cost at the posterior mean (the expectation by certainty equivalence, as for w) plus
      the sum over the scenarios of their soft-constraint penalties, so the plan keeps
      each scenario's predicted trajectory inside the constraints (the sum vanishes only
      when every scenario's does) while the cost is not hedged. (The plain mean of the
      cost over A_k's corners and centre weights the set's extreme points as if each were
      likely: it cost 2.4x nominal at theta* = (0.2, 0.5), docs/regime-study.md.)

    On a finite track two more options act on the track constraint, in either mode:
    ``track_backoff`` [m] tightens it by ``track_backoff * eps_k / eps_0`` (eps_0: the
    support's radius), a back-off that vanishes as A_k shrinks; ``constraint_scenarios``
    adds that many points of A_k's 5 x 5 grid, those whose predicted cart goes furthest under
    the warm start, to the scenarios whose constraints the plan keeps (their cost is not
    counted in the ``"constraints"`` mode; in ``"paper"`` mode they join the worst case).

    ``radius`` in :meth:`diagnostics` is eps_k of A_k (of its planning box),
    ``ambiguity_set`` that box, ``credible_region`` the filter's level-``credible_level``
    region (eq. 14's candidate C_k under the eq. 14 rules).
    """

    name = "risk-averse"
    keeps_ambiguity = True

    @dataclasses.dataclass(frozen=True)
    class Config(MPCAgent.Config, ScenarioConfig, SmoothingConfig, AmbiguityConfig, HedgeConfig):
        """Nominal's keys, ``n_scenarios``, ``smoothing``, the ambiguity set's
        (:class:`~riskmpc.agents.estimation.estimator.AmbiguityConfig`) and
        :class:`HedgeConfig`. ``smoothing`` (used by the "paper" hedge) is 0.05 here, 0.01
        for the others: with 0.01 the paired median cost ratio to nominal at theta* =
        (0.05, 0.25) was 1.067 over 50 episodes, with 0.05 1.042."""

        smoothing: float = 0.05

    def _reset(self, observation: NDArray[np.float64], seed: int | None) -> None:
        super()._reset(observation, seed)
        self._points: tuple[Any, NDArray[np.float64] | None] = (None, None)

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        region = self.estimates.ambiguity_region()
        cached, points = self._points
        if cached is not region or points is None:  # A_k often stays the same for many steps
            points = np.array(region.scenarios(self.config.n_scenarios), dtype=float)
            self._points = (region, points)
        points = points.copy()  # the kernels take writeable arrays
        return points, Aggregator("max", np.full(len(points), 1.0 / len(points)),
                                  smoothing=self.config.smoothing)

    def _constraints(self, x: NDArray[np.float64], thetas: NDArray[np.float64], aggregator: Aggregator,
                     solver: Planner) -> tuple[NDArray[np.float64], Aggregator,
                                               NDArray[np.float64] | None, float | None, int]:
        c, estimator = self.config, self.estimates
        on_track = self.model.track_limit is not None and c.track_weight > 0.0
        track_start = None
        if on_track and c.track_backoff > 0.0:
            spread = estimator.ambiguity_region().radius / max(estimator.support_radius(), 1e-12)
            track_start = self.model.track_bound - c.track_margin - c.track_backoff * min(spread, 1.0)
        n_base = len(thetas)
        if on_track and c.constraint_scenarios > 0:
            candidates = np.asarray(estimator.ambiguity_region().scenarios(CONSTRAINT_CANDIDATES),
                                    dtype=float)
            far = kernels.max_cart_positions(x, self._plan, candidates, solver.weights)
            chosen = candidates[np.argsort(-far, kind="stable")[:c.constraint_scenarios]]
            thetas = np.vstack([thetas, chosen])
        if c.hedge == "paper":
            if len(thetas) > n_base:
                aggregator = Aggregator("max", np.full(len(thetas), 1.0 / len(thetas)),
                                        smoothing=c.smoothing)
            return thetas, aggregator, None, track_start, n_base
        mean = estimator.mean()[None, :]
        if not (on_track or c.limit_weight > 0.0):  # no soft constraint: every penalty is 0,
            return mean, Aggregator("mean", _ONE), None, None, 1  # so plan the mean's cost only
        # the posterior mean first: its cost (and penalty); then every scenario's penalty
        thetas = np.vstack([mean, thetas])
        scales = np.ones((len(thetas), 2))
        scales[1:, 0] = 0.0
        return thetas, Aggregator("mean", np.ones(len(thetas))), scales, track_start, 1


class OracleMPC(MPCAgent):
    """MPC that knows theta (``params=(m, l)``): the reference of oracle_ratio, never a baseline.

    Its LQR terms are solved exactly for its theta (no table), so it also works outside
    the prior box.

    **Selected swing-up.** The MPC is local: with the true theta, energy weight 5000 and
    horizon 15, it swings a short pole up in two swings where a learner misled towards a
    longer pole by its prior needs one (at theta* = (0.05, 0.25), 50 episodes: median cost
    3611 against nominal's 1302). So at each reset the oracle simulates the noise-free
    closed loop of ``selection_steps`` steps with its exact theta for ``energy_weight`` and
    each of ``select_energy_weights``, and runs the one of lowest simulated cost for the
    episode (``selected_energy_weight`` in :meth:`diagnostics`). Empty
    ``select_energy_weights`` or ``selection_steps = 0``: no selection.
    """

    name = "oracle"
    traits = AgentTraits(requires_true_params=True)
    learns = False

    @dataclasses.dataclass(frozen=True)
    class Config(PlanningConfig, SolverConfig):
        """The planner's keys (no estimator: it knows theta; one scenario, averaged) plus
        ``params``: the true ``(m [kg], l [m])`` (required),
        ``param_schedule``: the env's ``[(time [s], (m, l)), ...]`` when theta changes
        during the episode (the oracle then knows the changes too), ``select_energy_weights``
        (other energy weights to choose from) and ``selection_steps`` (length of the
        simulated episodes that choose)."""

        params: Any = None
        param_schedule: Any = None
        select_energy_weights: Any = (2000.0, 20000.0)
        selection_steps: int = 100

        def __post_init__(self) -> None:
            super().__post_init__()
            if self.params is None:
                raise ValueError("the oracle needs the true parameters: "
                                 "make_agent('oracle', model, params=(m, l))")
            params = self.params if isinstance(self.params, CartPoleParams) else CartPoleParams(*self.params)
            object.__setattr__(self, "params", params)
            if self.param_schedule is not None:
                object.__setattr__(self, "param_schedule", ParamSchedule.parse(self.param_schedule))
            weights = self.select_energy_weights
            if (not isinstance(weights, (list, tuple))
                    or not all(isinstance(w, (int, float)) and not isinstance(w, bool)
                               and np.isfinite(w) and w >= 0 for w in weights)):
                raise ValueError("select_energy_weights must be a list of finite numbers >= 0, "
                                 f"got {weights!r}")
            object.__setattr__(self, "select_energy_weights", tuple(float(w) for w in weights))
            if (not isinstance(self.selection_steps, (int, np.integer))
                    or isinstance(self.selection_steps, bool) or self.selection_steps < 0):
                raise ValueError(f"selection_steps must be an integer >= 0, got {self.selection_steps!r}")

    def __init__(self, model: CartPoleModel, **config: Any) -> None:
        super().__init__(model, **config)
        self._know(self.config.params)
        self._candidates: dict[float, OracleMPC] = {}
        self._delegate: OracleMPC | None = None

    def _new_estimator(self) -> Estimator | None:
        return None  # it knows theta

    def _know(self, params: CartPoleParams) -> None:
        """Plan with ``params`` from now on (exact LQR terms for them)."""
        self._theta = params.as_array()[None, :]
        p, k = discrete_lqr(self.model, self._theta[0])
        self._exact_lqr = (p[None], k[None])

    def _reset(self, observation: NDArray[np.float64], seed: int | None) -> None:
        super()._reset(observation, seed)
        c = self.config
        if self._theta[0].tolist() != [c.params.mass, c.params.length]:
            self._know(c.params)
        self._steps_taken = 0
        self._delegate, self.selected_energy_weight = None, c.energy_weight
        weights = dict.fromkeys((c.energy_weight, *c.select_energy_weights))
        if len(weights) > 1 and c.selection_steps > 0:
            x0 = tuple(np.asarray(observation, dtype=float).tolist())
            costs = {w: simulated_cost(self.model, self._candidate(w).config, x0) for w in weights}
            self.selected_energy_weight = min(costs, key=costs.__getitem__)  # first of ties
            self._delegate = self._candidate(self.selected_energy_weight)
            self._delegate.reset(observation, seed=seed)

    def _candidate(self, energy_weight: float) -> OracleMPC:
        if energy_weight not in self._candidates:
            config = {f.name: getattr(self.config, f.name) for f in dataclasses.fields(self.config)}
            config.update(energy_weight=energy_weight, select_energy_weights=())
            self._candidates[energy_weight] = OracleMPC(self.model, **config)
        return self._candidates[energy_weight]

    def _act(self, observation: NDArray[np.float64]) -> float:
        if self._delegate is not None:
            return self._delegate._act(observation)
        schedule = self.config.param_schedule
        if schedule is not None:
            params = schedule.theta_at(self._steps_taken, self.model.dt, self.config.params)
            if self._theta[0].tolist() != [params.mass, params.length]:
                self._know(params)
            self._steps_taken += 1
        return super()._act(observation)

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        return self._theta, Aggregator("mean", _ONE)

    def _lqr_terms(self, thetas: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self._exact_lqr

    def diagnostics(self) -> Diagnostics:
        """As :meth:`MPCAgent.diagnostics` (of the selected candidate), with ``estimate`` =
        the known theta and ``selected_energy_weight``."""
        agent = self._delegate if self._delegate is not None else self
        base = agent.diagnostics() if agent is not self else super().diagnostics()
        return {**base, "estimate": agent._theta[0].copy(),  # with a schedule: the current one
                "selected_energy_weight": self.selected_energy_weight}


@functools.lru_cache(maxsize=256)
def simulated_cost(model: CartPoleModel, config: OracleMPC.Config,
                   x0: tuple[float, float, float, float]) -> float:
    """Total stage cost of an oracle with ``config`` (no candidates of its own) over
    ``config.selection_steps`` noise-free steps from ``x0`` [m, m/s, rad, rad/s], with its
    true theta (``config.params``).

    A function of its arguments alone (the oracle draws no random numbers), so it is kept:
    the episodes of a study that start alike (every episode of a sweep cell, from rest)
    simulate each candidate once per process, not once per episode.
    """
    agent = OracleMPC(model, **{f.name: getattr(config, f.name) for f in dataclasses.fields(config)})
    agent.reset(np.array(x0), seed=0)
    x, total = x0, 0.0
    mass, length = config.params.as_array().tolist()
    for _ in range(config.selection_steps):
        u = float(agent.act(np.array(x))[0])
        total += model.stage_cost_scalar(x, u)
        x = model.step_scalar(x, u, mass, length)
    return total
