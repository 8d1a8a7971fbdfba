"""The MPC agents' planner: config, solver wiring, warm start, mode switch, fallback.

Every MPC agent is one :class:`MPCAgent` subclass that says which parameter scenarios it
plans over and how their costs are aggregated (:meth:`MPCAgent._scenarios`), and may say
how constraints enter the plan (:meth:`MPCAgent._constraints`); the solver, horizon,
iteration budget and planning cost are the same for all of them (a fair comparison).
Estimation is its collaborator's job
(:class:`~riskmpc.agents.estimation.estimator.Estimator`).

One control step (paper Algorithm 1, lines 5-12): the estimator assimilates the last
transition, the agent builds the scenarios, shifts the previous plan and appends a terminal
control (eq. 19), improves it with L-BFGS-B (eq. 20) and applies its first force.
Disturbances w are treated risk-neutrally by certainty equivalence: predictions use w = 0.

Planning cost (``terminal_cost``): "stage" is the paper's (V_f = the stage cost's state
part); "energy" adds pole-energy shaping; "lqr" the Riccati cost-to-go at the upright;
"hybrid" (default) plans with "energy" while the measured pole is more than
``catch_angle`` from upright and with "lqr" inside (the mode is fixed within one solve).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, ClassVar, cast

import numpy as np
from numpy.typing import NDArray

from riskmpc.agents.base import BaseAgent
from riskmpc.agents.config import ConfigSection, check, check_choice, check_int, check_number
from riskmpc.agents.diagnostics import Diagnostics
from riskmpc.agents.estimation.estimator import Estimator, FilterConfig, MisspecificationConfig
from riskmpc.agents.mpc import kernels
from riskmpc.agents.mpc.aggregation import Aggregator
from riskmpc.agents.mpc.lqr import LazyLqrTable, LqrTable, lqr_table
from riskmpc.agents.mpc.solver import POLICIES, Planner, PlanningCost, PlanResult, PlanSolver
from riskmpc.envs.model import CartPoleModel

TERMINAL_COSTS = ("stage", "energy", "lqr", "hybrid")
#: Largest integer settings of the planner: beyond them a worker runs out of memory or time.
MAXIMA = {"horizon": 1000, "max_iterations": 10_000, "catch_iterations": 10_000}


@dataclasses.dataclass(frozen=True)
class PlanningConfig(ConfigSection):
    """The planning problem's config keys, the same for every MPC agent (a fair
    comparison; defaults = the ``default`` preset).

    Attributes:
        horizon: N, steps of the plan (paper: 5).
        terminal_cost: "stage" (paper), "energy", "lqr" or "hybrid" (see module doc).
        energy_weight: w_e of the energy terminal term.
        cart_weight: energy terminal: factor on the p and p_dot terminal weights.
        catch_angle: "hybrid": use the LQR terminal when ``|q - pi| <`` this [rad].
        angle_backoff: plan towards ``q = pi - angle_backoff`` [rad] (the reported
            cost stays the paper's).
        angle_margin: the soft ``|q| <= pi`` penalty starts at ``pi - angle_margin``.
        limit_weight: weight of that soft penalty (0: off).
        track_margin: on a finite track (the model's ``track_limit``), the soft
            ``|p| <= track_limit`` penalty starts at ``track_limit - track_margin`` [m].
        track_weight: weight of that soft penalty [1/m^2] (0: ignore the track); no
            effect without a track limit.
        restarts: in swing-up mode also try the constant plans +-u_max as starts.
    """

    horizon: int = 15
    terminal_cost: str = "hybrid"
    energy_weight: float = 5000.0
    cart_weight: float = 300.0
    catch_angle: float = 0.6
    angle_backoff: float = 0.0
    angle_margin: float = 0.0
    limit_weight: float = 0.0
    track_margin: float = 0.05
    track_weight: float = 1.0e6
    restarts: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        check_int(self, "horizon", 1, MAXIMA["horizon"])
        check_choice(self, "terminal_cost", TERMINAL_COSTS)
        check(isinstance(self.catch_angle, (int, float)) and 0.0 < self.catch_angle <= math.pi,
              f"catch_angle must lie in (0, pi], got {self.catch_angle!r}")
        check(isinstance(self.restarts, bool), f"restarts must be True or False, got {self.restarts!r}")
        for key in ("energy_weight", "cart_weight", "angle_backoff", "angle_margin",
                    "limit_weight", "track_margin", "track_weight"):
            check_number(self, key)


@dataclasses.dataclass(frozen=True)
class SolverConfig(ConfigSection):
    """The L-BFGS-B solver's config keys.

    Attributes:
        policy: "optimal" (L-BFGS-B to a tight tolerance, at most ``max_iterations``)
            or "suboptimal" (at most ``max_iterations`` iterations from the warm
            start, stopping early at a looser tolerance; never worse than the warm
            start, paper eq. 20).
        max_iterations: L-BFGS-B iteration cap per step.
        time_budget: wall-clock budget per solve [s], or None (anytime mode).
        catch_iterations: "hybrid": iteration cap in the LQR (catch) mode, where the
            shifted plan is nearly optimal already.
    """

    policy: str = "suboptimal"
    max_iterations: int = 15
    time_budget: float | None = None
    catch_iterations: int = 5

    def __post_init__(self) -> None:
        super().__post_init__()
        for key in ("max_iterations", "catch_iterations"):
            check_int(self, key, 1, MAXIMA[key])
        check_choice(self, "policy", POLICIES)
        check(self.time_budget is None or (isinstance(self.time_budget, (int, float))
                                           and 0 < self.time_budget < math.inf),
              f"time_budget must be None or a positive number of seconds, got {self.time_budget!r}")


@dataclasses.dataclass(frozen=True)
class ScenarioConfig(ConfigSection):
    """``n_scenarios``: parameter scenarios per solve (ambiguity-set points, tube points,
    posterior draws for stochastic and cvar)."""

    n_scenarios: int = 5

    def __post_init__(self) -> None:
        super().__post_init__()
        check_int(self, "n_scenarios", 1, 10_000)


@dataclasses.dataclass(frozen=True)
class SmoothingConfig(ConfigSection):
    """``smoothing``: the relative temperature (> 0) of the smooth max / smooth CVaR."""

    smoothing: float = 0.01

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number(self, "smoothing", 0.0, open_low=True)


class MPCAgent(BaseAgent):
    """Base of the MPC family: the planner. Subclasses say which parameter scenarios it
    plans over and how their costs are aggregated (:meth:`_scenarios`), and may change how
    constraints enter the plan (:meth:`_constraints`); what the agent knows of theta it
    asks its :class:`~riskmpc.agents.estimation.estimator.Estimator` (``self.estimator``,
    None for an agent without one)."""

    name = "mpc"
    uses_blas = False
    #: whether the agent plans with what its filter learned (then its estimator runs the
    #: misspecification test); the tube does not
    learns: ClassVar[bool] = True
    #: whether its estimator keeps the ambiguity set A_k
    keeps_ambiguity: ClassVar[bool] = False

    @dataclasses.dataclass(frozen=True)
    class Config(PlanningConfig, SolverConfig, FilterConfig, MisspecificationConfig):
        """:class:`PlanningConfig`, :class:`SolverConfig`,
        :class:`~riskmpc.agents.estimation.estimator.FilterConfig` and
        :class:`~riskmpc.agents.estimation.estimator.MisspecificationConfig`: nominal's keys."""

    def __init__(self, model: CartPoleModel, **config: Any) -> None:
        super().__init__(model, **config)
        c = self.config
        limits = dict(angle_backoff=c.angle_backoff, angle_margin=c.angle_margin,
                      limit_weight=c.limit_weight, track_margin=c.track_margin,
                      track_weight=c.track_weight)
        swing = PlanningCost("energy", c.energy_weight, cart_weight=c.cart_weight, **limits)
        modes = {"hybrid": (swing, PlanningCost("lqr", **limits)),
                 "energy": (swing, swing)}
        far, near = modes.get(c.terminal_cost, (PlanningCost(c.terminal_cost, **limits),) * 2)
        solver = dict(horizon=c.horizon, policy=c.policy, max_iterations=c.max_iterations,
                      time_budget=c.time_budget)
        self._far: Planner = PlanSolver(self.model, cost=far, **solver)
        self._near: Planner = self._far if near is far else PlanSolver(
            self.model, cost=near, **{**solver, "max_iterations": c.catch_iterations})
        self._prior_lqr = lqr_table(self.model) if "lqr" in (far.terminal, near.terminal) else None
        self._lqr: LqrTable | LazyLqrTable | None = self._prior_lqr
        self.estimator = self._new_estimator()

    # --- strategy -------------------------------------------------------------------------
    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        """Parameter scenarios ``(S, 2)`` and their aggregator for this step."""
        raise NotImplementedError

    def _constraints(self, x: NDArray[np.float64], thetas: NDArray[np.float64], aggregator: Aggregator,
                     solver: Planner) -> tuple[NDArray[np.float64], Aggregator,
                                               NDArray[np.float64] | None, float | None, int]:
        """How this step's constraints enter the plan: ``(thetas, aggregator, scales,
        track_start, n_warm)`` for :meth:`PlanSolver.step` (or ``solve``); the warm start (eq. 19) is
        built on the first ``n_warm`` scenarios. The default: the soft constraints are part
        of each scenario's cost (``scales`` None) and start where the cost says."""
        return thetas, aggregator, None, None, len(thetas)

    def _lqr_terms(self, thetas: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(P (S, 4, 4), K (S, 4))`` for the scenarios (table lookup)."""
        assert self._lqr is not None, "planning with the LQR terminal cost builds the table"
        return self._lqr.lookup(thetas)

    @property
    def estimates(self) -> Estimator:
        """The estimator of an agent that has one (what the scenarios are built from)."""
        if self.estimator is None:
            raise AttributeError(f"{self.name} has no estimator")
        return self.estimator

    # --- BaseAgent ---------------------------------------------------------------------------
    def _new_estimator(self) -> Estimator | None:
        """The agent's estimation collaborator (None: it plans without one, the oracle)."""
        return Estimator(self.model, self.config, test=self.learns, ambiguity=self.keeps_ambiguity)

    def _reset(self, observation: NDArray[np.float64], seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)
        if self.estimator is not None:
            self.estimator.reset(self.rng)
        self._plan = np.zeros(self.config.horizon)
        self._previous: tuple[NDArray[np.float64], float] | None = None
        self._failures = 0
        self._diag: dict[str, Any] = {}
        self._lqr = self._prior_lqr

    def _act(self, observation: NDArray[np.float64]) -> float:
        start = time.perf_counter()
        estimator = self.estimator
        if estimator is not None:
            transition = None if self._previous is None else (*self._previous, observation)
            estimator.step(transition)
            if estimator.widened and self._lqr is self._prior_lqr and self._lqr is not None:
                self._lqr = LazyLqrTable(self.model)  # the table's 9 x 9 grid is too coarse there
        near = abs(observation[2] - self.model.target[2]) < self.config.catch_angle
        solver = self._near if near else self._far
        thetas, aggregator = self._scenarios()
        thetas, aggregator, scales, track_start, n_warm = self._constraints(observation, thetas,
                                                                            aggregator, solver)
        if solver.cost.terminal == "lqr":
            p, k = self._lqr_terms(thetas)
        else:
            p, k = np.zeros((len(thetas), 4, 4)), None
        restarts = self.config.restarts and not near
        if isinstance(solver, PlanSolver) and solver.time_budget is None:  # one compiled call
            result, next_plan = solver.step(observation, thetas, aggregator, self._plan, p, k,
                                            n_warm, restarts, scales, track_start)
            plan = result.plan
            self._failures += int(result.failed)
        else:  # a drop-in planner (the IPOPT peer), or the anytime mode
            plan, result = self._solve(solver, observation, thetas, aggregator, p, restarts,
                                       scales, track_start)
            next_plan = self._warm_start(observation, plan, thetas[:n_warm], solver,
                                         None if k is None else k[:n_warm])
        self._plan = next_plan
        self._previous = (observation, float(np.float32(plan[0])))  # the force as applied
        self._diag = {"solve_time": result.solve_time, "iterations": result.iterations,
                      "evaluations": result.evaluations, "solver_failures": self._failures,
                      "plan_value": result.value, "warm_value": result.warm_value,
                      "mode": "catch" if solver is self._near and self._near is not self._far
                      else "swing", "n_scenarios": len(thetas), "plan": plan,
                      "scenarios": thetas,
                      "step_time": time.perf_counter() - start}
        return float(plan[0])

    def _solve(self, solver: Planner, x: NDArray[np.float64], thetas: NDArray[np.float64],
               aggregator: Aggregator, terminal_p: NDArray[np.float64], restarts: bool,
               scales: NDArray[np.float64] | None,
               track_start: float | None) -> tuple[NDArray[np.float64], PlanResult]:
        """``(plan, result)`` of ``solver.solve`` from the warm start (and, with ``restarts``,
        the constant plans ``+-u_max``); the warm start clipped, NaN as 0, if it failed
        (counted) (what :meth:`PlanSolver.step` does compiled)."""
        bound = self.model.force_bound
        guesses: tuple[NDArray[np.float64], ...] = ()
        if restarts:
            guesses = (np.full(self.config.horizon, bound), np.full(self.config.horizon, -bound))
        result = solver.solve(x, thetas, aggregator, self._plan, terminal_p, guesses, scales,
                              track_start)
        plan = result.plan
        if result.failed or not all(map(math.isfinite, plan.tolist())):
            self._failures += 1
            plan = np.nan_to_num(np.clip(self._plan, -bound, bound))
        return plan, result

    def _warm_start(self, x: NDArray[np.float64], plan: NDArray[np.float64],
                    thetas: NDArray[np.float64], solver: Planner,
                    gains: NDArray[np.float64] | None) -> NDArray[np.float64]:
        """Paper eq. 19: ``{v_1, ..., v_{N-1}, v_f}``; ``v_f`` is the LQR law at the
        predicted terminal state (mean scenario) when planning with the LQR terminal cost,
        else 0."""
        if gains is None:
            return np.append(plan[1:], 0.0)
        return kernels.shifted_plan(np.asarray(x, dtype=np.float64), plan, thetas, solver.weights,
                                    gains, self.model.force_bound)

    def diagnostics(self) -> Diagnostics:
        """After each ``act`` (keys of :class:`~riskmpc.agents.diagnostics.Diagnostics`):
        solve_time [s], step_time [s] (estimator + scenarios + solve), iterations,
        evaluations, solver_failures (cumulative), plan_value, warm_value (eq. 20:
        plan_value <= warm_value), mode ("swing"/"catch"), n_scenarios, plan, scenarios; and
        what the estimator reports
        (:meth:`~riskmpc.agents.estimation.estimator.Estimator.diagnostics`)."""
        out = cast(Diagnostics, dict(self._diag))
        if self.estimator is not None and self._started:
            out.update(self.estimator.diagnostics())
        return out
