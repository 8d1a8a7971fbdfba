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
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from riskmpc.agents.diagnostics import AgentTraits, Diagnostics
from riskmpc.agents.estimation.ambiguity import AMBIGUITY_RULES
from riskmpc.agents.estimation.regions import BoxRegion
from riskmpc.agents.mpc import kernels
from riskmpc.agents.mpc.agent import MISSPECIFICATION_KEYS, MPCAgent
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
    #: one scenario, averaged: no scenario count, no smoothing
    ignored_keys = MPCAgent.ignored_keys | {"n_scenarios", "smoothing"}

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        return self.filter.mean()[None, :], Aggregator("mean", _ONE)


class TubeMPC(MPCAgent):
    """Worst case over a fixed tube: ``n_scenarios`` points of the prior box (it does not
    learn; its filter runs only so that its estimation error is reported). ``radius`` in
    :meth:`diagnostics` is the tube's."""

    name = "tube"
    learns = False
    ignored_keys = MPCAgent.ignored_keys | MISSPECIFICATION_KEYS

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
        assert self._tube_lqr is not None, "planning with the LQR terminal cost builds the table"
        return self._tube_lqr

    def _region_diagnostics(self) -> Diagnostics:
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
    ignored_keys = MPCAgent.ignored_keys | {"smoothing"}  # the mean needs no smoothing

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        draws = self._draws()
        return draws, Aggregator("mean", np.full(len(draws), 1.0 / len(draws)))


class CVaRMPC(_PosteriorDraws):
    """CVaR_alpha of the cost over ``n_scenarios`` posterior draws (a coherent risk measure
    of the paper's framework, Section 3)."""

    name = "cvar"
    ignored_keys: ClassVar[frozenset[str]] = frozenset()

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        draws = self._draws()
        return draws, Aggregator("cvar", np.full(len(draws), 1.0 / len(draws)),
                                 smoothing=self.config.smoothing, alpha=self.config.alpha)


class RiskAverseMPC(MPCAgent):
    """Bayesian risk-averse MPC (paper Algorithm 1): the worst case over ``n_scenarios``
    points (corners and centre) of the ambiguity set A_k at level ``level``.

    ``rule`` says how A_k is built (A_0 = the prior box for every rule):

    - ``"confidence-sequence"`` (default): the time-uniform set
      ``A_k = A_{k-1} ∩ {theta : pi_k(theta) >= (1 - level) pi_0(theta)}`` on the exact
      grid likelihood (:class:`~riskmpc.agents.estimation.GridPosterior`, ``grid_nodes``
      per axis), which holds theta* at every step at once with probability >= ``level``;
    - ``"paper"``: eq. 14 on the particle filter's level-``level`` credible regions;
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
    ``ambiguity_set`` that box, ``credible_region`` the filter's level-``level`` region.
    """

    name = "risk-averse"

    @dataclasses.dataclass(frozen=True)
    class Config(MPCAgent.Config):
        """:class:`MPCAgent.Config` plus ``rule`` (see the class) and ``grid_nodes`` (odd,
        >= 9: nodes per axis of the confidence sequence's grid). ``smoothing`` is 0.05
        here (0.01 for the others): with 0.01 the paired median cost ratio to nominal at
        theta* = (0.05, 0.25) was 1.067 over 50 episodes, with 0.05 1.042 (and 1.008 /
        0.997 / 1.000 / 1.009 at the other corners and (0.2, 0.5))."""

        rule: str = "confidence-sequence"
        grid_nodes: int = 33
        smoothing: float = 0.05
        hedge: str = "constraints"
        track_backoff: float = 0.0
        constraint_scenarios: int = 0

        def __post_init__(self) -> None:
            super().__post_init__()
            if self.hedge not in HEDGES:
                raise ValueError(f"hedge must be one of {HEDGES}, got {self.hedge!r}")
            if not (isinstance(self.track_backoff, (int, float)) and not isinstance(self.track_backoff, bool)
                    and 0.0 <= self.track_backoff < 1e3):
                raise ValueError(f"track_backoff must be a number of metres in [0, 1000), got "
                                 f"{self.track_backoff!r}")
            if (not isinstance(self.constraint_scenarios, (int, np.integer))
                    or isinstance(self.constraint_scenarios, bool)
                    or not 0 <= self.constraint_scenarios <= CONSTRAINT_CANDIDATES):
                raise ValueError(f"constraint_scenarios must be an integer in [0, "
                                 f"{CONSTRAINT_CANDIDATES}], got {self.constraint_scenarios!r}")
            if self.rule not in AMBIGUITY_RULES:
                raise ValueError(f"rule must be one of {AMBIGUITY_RULES}, got {self.rule!r}")
            if (not isinstance(self.grid_nodes, (int, np.integer)) or isinstance(self.grid_nodes, bool)
                    or self.grid_nodes < 9 or self.grid_nodes % 2 == 0):
                raise ValueError(f"grid_nodes must be an odd integer >= 9, got {self.grid_nodes!r}")

    def _reset(self, observation: NDArray[np.float64], seed: int | None) -> None:
        super()._reset(observation, seed)
        self._new_ambiguity()

    def _new_ambiguity(self) -> None:
        """A_0 = the support (the prior box, or the box a recovery widened it to)."""
        from riskmpc.agents.estimation import AmbiguitySet, GridPosterior

        c, support = self.config, self.support
        self.grid: GridPosterior | None = None
        self.ambiguity: AmbiguitySet | None = None
        if c.rule == "confidence-sequence":
            self.grid = GridPosterior(support, level=c.level, n_nodes=c.grid_nodes)
        else:
            self.ambiguity = AmbiguitySet(c.level, c.region, c.n_scenarios, rule=c.rule,
                                          support=(support.prior_low, support.prior_high))
        self._points: tuple[Any, NDArray[np.float64] | None] = (None, None)

    def _restart_estimators(self, transitions: NDArray[np.float64]) -> None:
        """The filter and A_k restart on the new support from the kept transitions.

        What the guarantee becomes: Ville's bound holds for a prior fixed before the data
        it is applied to. Here the new support was chosen *from* the replayed transitions,
        so ``P(theta* in A_k for all k) >= level`` is no longer proven after a recovery;
        it holds again, for the transitions that follow, with respect to the new support
        taken as the prior given the past. The report's ``ambiguity_coverage`` measures it.
        """
        super()._restart_estimators(transitions)
        self._new_ambiguity()  # eq. 14's set is updated from the new filter in _scenarios
        if self.grid is not None:
            for row in transitions:
                self.grid.update(row[:4], float(row[4]), row[5:])

    def _observe(self, x_prev: NDArray[np.float64], u_prev: float, x: NDArray[np.float64]) -> None:
        if self.grid is not None:
            self.grid.update(x_prev, u_prev, x)

    @property
    def ambiguity_region(self) -> Any:
        """A_k as the planner uses it (a :class:`~riskmpc.agents.estimation.BoxRegion`
        for the confidence sequence)."""
        if self.grid is not None:
            return self.grid.ambiguity_box()
        assert self.ambiguity is not None, "one of the two is built"
        return self.ambiguity.region

    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        if self.ambiguity is not None:
            self.ambiguity.update(self.filter.particles, self.filter.weights)
        region = self.ambiguity_region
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
        c = self.config
        on_track = self.model.track_limit is not None and c.track_weight > 0.0
        track_start = None
        if on_track and c.track_backoff > 0.0:
            spread = self.ambiguity_region.radius / max(BoxRegion(self.support.prior_low,
                                                                  self.support.prior_high).radius, 1e-12)
            track_start = self.model.track_bound - c.track_margin - c.track_backoff * min(spread, 1.0)
        n_base = len(thetas)
        if on_track and c.constraint_scenarios > 0:
            candidates = np.asarray(self.ambiguity_region.scenarios(CONSTRAINT_CANDIDATES), dtype=float)
            far = kernels.max_cart_positions(x, self._plan, candidates, solver.weights)
            chosen = candidates[np.argsort(-far, kind="stable")[:c.constraint_scenarios]]
            thetas = np.vstack([thetas, chosen])
        if c.hedge == "paper":
            if len(thetas) > n_base:
                aggregator = Aggregator("max", np.full(len(thetas), 1.0 / len(thetas)),
                                        smoothing=c.smoothing)
            return thetas, aggregator, None, track_start, n_base
        # the posterior mean first: its cost (and penalty); then every scenario's penalty
        thetas = np.vstack([self.filter.mean()[None, :], thetas])
        scales = np.ones((len(thetas), 2))
        scales[1:, 0] = 0.0
        return thetas, Aggregator("mean", np.ones(len(thetas))), scales, track_start, 1

    def _region_diagnostics(self) -> Diagnostics:
        region = self.ambiguity_region
        if self.ambiguity is not None:
            candidate = self.ambiguity.candidate or region
        else:
            candidate = self.filter.credible_region(self.config.level, self.config.region)
        low, high = region.bounding_box()
        return {"credible_region": candidate, "radius": float(region.radius),
                "ambiguity_set": region, "ambiguity_low": np.asarray(low, dtype=float),
                "ambiguity_high": np.asarray(high, dtype=float)}


class OracleMPC(MPCAgent):
    """MPC that knows theta (``params=(m, l)``): the reference for regret, never a baseline.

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
    uses_filter = False
    learns = False
    #: no filter, no credible regions, one scenario (the true theta), averaged
    ignored_keys = MPCAgent.ignored_keys | MISSPECIFICATION_KEYS | {
        "n_particles", "resample_ess", "level", "region", "n_scenarios", "smoothing"}

    @dataclasses.dataclass(frozen=True)
    class Config(MPCAgent.Config):
        """:class:`MPCAgent.Config` plus ``params``: the true ``(m [kg], l [m])`` (required),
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
            costs = {w: self._simulated_cost(self._candidate(w), observation, seed) for w in weights}
            self.selected_energy_weight = min(costs, key=costs.__getitem__)  # first of ties
            self._delegate = self._candidate(self.selected_energy_weight)
            self._delegate.reset(observation, seed=seed)

    def _candidate(self, energy_weight: float) -> OracleMPC:
        if energy_weight not in self._candidates:
            config = {f.name: getattr(self.config, f.name) for f in dataclasses.fields(self.config)
                      if f.name not in self.ignored_keys}
            config.update(energy_weight=energy_weight, select_energy_weights=())
            self._candidates[energy_weight] = OracleMPC(self.model, **config)
        return self._candidates[energy_weight]

    def _simulated_cost(self, agent: OracleMPC, x0: NDArray[np.float64], seed: int | None) -> float:
        """Total stage cost of ``agent`` over ``selection_steps`` noise-free steps from ``x0``."""
        agent.reset(x0, seed=seed)
        x, total = x0, 0.0
        for _ in range(self.config.selection_steps):
            u = float(agent.act(x)[0])
            total += self.model.stage_cost_scalar(tuple(x.tolist()), u)
            x = self.model.step(x, u, self._theta[0])
        return total

    def _act(self, observation: NDArray[np.float64]) -> float:
        if self._delegate is not None:
            return self._delegate._act(observation)
        schedule = self.config.param_schedule
        if schedule is not None:
            params = schedule.at(self._steps_taken * self.model.dt) or self.config.params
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
