"""The MPC agents' shared machinery: config, estimator, warm start, mode switch, fallback.

Every MPC agent is one :class:`MPCAgent` subclass that only says which parameter
scenarios it plans over and how their costs are aggregated
(:meth:`MPCAgent._scenarios`); the solver, horizon, iteration budget, planning cost and
scenario count are the same for all of them (a fair comparison).

One control step (paper Algorithm 1, lines 5-12): update the particle filter with the last
transition, build the scenarios (and the ambiguity set), shift the previous plan and append
a terminal control (eq. 19), improve it with L-BFGS-B (eq. 20) and apply its first force.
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
from typing import TYPE_CHECKING, Any, ClassVar, cast

import numpy as np
from numpy.typing import NDArray

from riskmpc.agents.base import BaseAgent
from riskmpc.agents.diagnostics import Diagnostics
from riskmpc.agents.mpc import kernels
from riskmpc.agents.mpc.aggregation import Aggregator
from riskmpc.agents.mpc.lqr import LazyLqrTable, LqrTable, lqr_table
from riskmpc.agents.mpc.solver import POLICIES, Planner, PlanningCost, PlanSolver
from riskmpc.envs.model import CartPoleModel

if TYPE_CHECKING:
    from riskmpc.agents.estimation import MisspecificationTest

TERMINAL_COSTS = ("stage", "energy", "lqr", "hybrid")
MISSPECIFICATION = ("recover", "detect", "off")
#: keys of the misspecification test (ignored by agents that do not learn theta)
MISSPECIFICATION_KEYS = frozenset({"misspecification", "misspecification_alpha",
                                   "forget_window", "search_factor"})
#: a widened support reaches this factor beyond the thetas that explain the data
SUPPORT_PAD = 1.2
REGIONS = ("eti", "hpd")
#: Largest integer settings a Config accepts: beyond them a worker runs out of memory or
#: time (1e6 particles: a risk-averse worker peaks near 350 MB, ~2 s per step).
MAXIMA = {"horizon": 1000, "n_particles": 1_000_000, "n_scenarios": 10_000,
          "max_iterations": 10_000, "catch_iterations": 10_000}


def _check(ok: bool | np.bool_, message: str) -> None:
    if not ok:
        raise ValueError(message)


class MPCAgent(BaseAgent):
    """Base of the MPC family; subclasses implement :meth:`_scenarios`."""

    name = "mpc"
    uses_filter: ClassVar[bool] = True
    #: whether the agent plans with what its filter learned (then it runs the
    #: misspecification test); the tube and the oracle do not
    learns: ClassVar[bool] = True
    #: only the cvar agent reads ``alpha``; subclasses name what else they ignore
    ignored_keys: ClassVar[frozenset[str]] = frozenset({"alpha"})

    @dataclasses.dataclass(frozen=True)
    class Config:
        """Config keys of the MPC agents (defaults = the ``default`` preset); an agent
        refuses the keys it does not use (its ``ignored_keys``).

        Attributes:
            horizon: N, steps of the plan (paper: 5).
            policy: "optimal" (L-BFGS-B to a tight tolerance, at most ``max_iterations``)
                or "suboptimal" (at most ``max_iterations`` iterations from the warm
                start, stopping early at a looser tolerance; never worse than the warm
                start, paper eq. 20).
            max_iterations: L-BFGS-B iteration cap per step.
            time_budget: wall-clock budget per solve [s], or None (anytime mode).
            terminal_cost: "stage" (paper), "energy", "lqr" or "hybrid" (see module doc).
            energy_weight: w_e of the energy terminal term.
            cart_weight: energy terminal: factor on the p and p_dot terminal weights.
            catch_angle: "hybrid": use the LQR terminal when ``|q - pi| <`` this [rad].
            catch_iterations: "hybrid": iteration cap in that LQR (catch) mode, where the
                shifted plan is nearly optimal already.
            angle_backoff: plan towards ``q = pi - angle_backoff`` [rad] (the reported
                cost stays the paper's).
            angle_margin: the soft ``|q| <= pi`` penalty starts at ``pi - angle_margin``.
            limit_weight: weight of that soft penalty (0: off).
            track_margin: on a finite track (the model's ``track_limit``), the soft
                ``|p| <= track_limit`` penalty starts at ``track_limit - track_margin`` [m].
            track_weight: weight of that soft penalty [1/m^2] (0: ignore the track); no
                effect without a track limit.
            restarts: in swing-up mode also try the constant plans +-u_max as starts.
            n_particles: particle-filter size (paper: 1000).
            resample_ess: resample the particles when their ESS falls below this share of
                ``n_particles``; 1 = every step (the paper).
            level: credible level of the regions (paper: 0.9).
            region: "eti" or "hpd" credible regions.
            n_scenarios: parameter scenarios per solve (ambiguity-set points, tube points,
                posterior draws for stochastic and cvar).
            alpha: CVaR tail fraction in (0, 1] (cvar agent).
            smoothing: relative temperature of the smooth max / smooth CVaR.
            misspecification: "recover" (test, then widen the support or forget, see
                :meth:`MPCAgent._recover`), "detect" (test and report only) or "off";
                the test is :class:`~riskmpc.agents.estimation.MisspecificationTest`.
            misspecification_alpha: the test's false-alarm probability per episode
                (per segment after a recovery).
            forget_window: how far back a parameter change is looked for when forgetting:
                the transitions after the most likely change among the last
                ``forget_window`` are kept
                (:meth:`~riskmpc.agents.estimation.MisspecificationTest.change_point`).
            search_factor: recovery looks for a theta in the support box scaled by this
                factor outwards (``[low / f, high * f]``).
        """

        horizon: int = 15
        policy: str = "suboptimal"
        max_iterations: int = 15
        time_budget: float | None = None
        terminal_cost: str = "hybrid"
        energy_weight: float = 5000.0
        cart_weight: float = 300.0
        catch_angle: float = 0.6
        catch_iterations: int = 5
        angle_backoff: float = 0.0
        angle_margin: float = 0.0
        limit_weight: float = 0.0
        track_margin: float = 0.05
        track_weight: float = 1.0e6
        restarts: bool = True
        n_particles: int = 1000
        resample_ess: float = 0.5
        level: float = 0.9
        region: str = "eti"
        n_scenarios: int = 5
        alpha: float = 0.2
        smoothing: float = 0.01
        misspecification: str = "recover"
        misspecification_alpha: float = 0.01
        forget_window: int = 20
        search_factor: float = 10.0

        def __post_init__(self) -> None:
            for key in ("horizon", "max_iterations", "catch_iterations", "n_particles",
                        "n_scenarios", "forget_window"):
                value = getattr(self, key)
                _check(isinstance(value, (int, np.integer)) and not isinstance(value, bool)
                       and value >= 1, f"{key} must be an integer >= 1, got {value!r}")
            _check(self.n_particles >= 2, f"n_particles must be >= 2, got {self.n_particles}")
            for key, most in MAXIMA.items():
                _check(getattr(self, key) <= most, f"{key} must be at most {most} (memory and "
                       f"time grow with it), got {getattr(self, key)!r}")
            _check(self.policy in POLICIES, f"policy must be one of {POLICIES}, got {self.policy!r}")
            _check(self.terminal_cost in TERMINAL_COSTS,
                   f"terminal_cost must be one of {TERMINAL_COSTS}, got {self.terminal_cost!r}")
            _check(self.region in REGIONS, f"region must be one of {REGIONS}, got {self.region!r}")
            _check(self.time_budget is None or (isinstance(self.time_budget, (int, float))
                                                and 0 < self.time_budget < math.inf),
                   f"time_budget must be None or a positive number of seconds, got {self.time_budget!r}")
            _check(0.0 < self.level < 1.0, f"level must lie in (0, 1), got {self.level!r}")
            _check(isinstance(self.resample_ess, (int, float)) and 0.0 < self.resample_ess <= 1.0,
                   f"resample_ess must lie in (0, 1], got {self.resample_ess!r}")
            _check(0.0 < self.alpha <= 1.0, f"alpha must lie in (0, 1], got {self.alpha!r}")
            _check(0.0 < self.catch_angle <= math.pi,
                   f"catch_angle must lie in (0, pi], got {self.catch_angle!r}")
            _check(isinstance(self.restarts, bool), f"restarts must be True or False, got {self.restarts!r}")
            for key in ("energy_weight", "cart_weight", "angle_backoff", "angle_margin",
                        "limit_weight", "track_margin", "track_weight", "smoothing"):
                value = getattr(self, key)
                _check(isinstance(value, (int, float)) and math.isfinite(value) and value >= 0,
                       f"{key} must be a finite number >= 0, got {value!r}")
            _check(self.smoothing > 0, f"smoothing must be > 0, got {self.smoothing!r}")
            _check(self.misspecification in MISSPECIFICATION,
                   f"misspecification must be one of {MISSPECIFICATION}, got {self.misspecification!r}")
            _check(isinstance(self.misspecification_alpha, float)
                   and 0.0 < self.misspecification_alpha < 1.0,
                   f"misspecification_alpha must lie in (0, 1), got {self.misspecification_alpha!r}")
            _check(isinstance(self.search_factor, (int, float)) and 1.0 <= self.search_factor < math.inf,
                   f"search_factor must be a finite number >= 1, got {self.search_factor!r}")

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

    # --- strategy -------------------------------------------------------------------------
    def _scenarios(self) -> tuple[NDArray[np.float64], Aggregator]:
        """Parameter scenarios ``(S, 2)`` and their aggregator for this step."""
        raise NotImplementedError

    def _constraints(self, x: NDArray[np.float64], thetas: NDArray[np.float64], aggregator: Aggregator,
                     solver: Planner) -> tuple[NDArray[np.float64], Aggregator,
                                               NDArray[np.float64] | None, float | None, int]:
        """How this step's constraints enter the plan: ``(thetas, aggregator, scales,
        track_start, n_warm)`` for :meth:`PlanSolver.solve`; the warm start (eq. 19) is
        built on the first ``n_warm`` scenarios. The default: the soft constraints are part
        of each scenario's cost (``scales`` None) and start where the cost says."""
        return thetas, aggregator, None, None, len(thetas)

    def _observe(self, x_prev: NDArray[np.float64], u_prev: float, x: NDArray[np.float64]) -> None:
        """Hook: each transition ``x_prev --u_prev--> x`` as it is seen (after the filter's
        update, before :meth:`_scenarios`); for estimators beside the particle filter."""

    def _lqr_terms(self, thetas: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(P (S, 4, 4), K (S, 4))`` for the scenarios (table lookup)."""
        assert self._lqr is not None, "planning with the LQR terminal cost builds the table"
        return self._lqr.lookup(thetas)

    def _region_diagnostics(self) -> Diagnostics:
        region = self.filter.credible_region(self.config.level, self.config.region)
        return {"credible_region": region, "radius": float(region.radius)}

    # --- BaseAgent ---------------------------------------------------------------------------
    def _reset(self, observation: NDArray[np.float64], seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)
        if self.uses_filter:
            self.filter = self._new_filter(self.model)
        self._plan = np.zeros(self.config.horizon)
        self._previous: tuple[NDArray[np.float64], float] | None = None
        self._failures = 0
        self._filter_step = None
        self._diag: dict[str, Any] = {}
        self._lqr = self._prior_lqr
        self.support = self.model  # the estimators' model: the prior box, or a widened one
        self._test: MisspecificationTest | None = None
        self._detected_at: int | None = None
        self._n_seen = self._recoveries = 0
        if self.learns and self.config.misspecification != "off":
            from riskmpc.agents.estimation import MisspecificationTest

            self._test = MisspecificationTest(self.model, alpha=self.config.misspecification_alpha)

    def _new_filter(self, support: CartPoleModel) -> Any:
        from riskmpc.agents.estimation import ParticleFilter

        ess = self.config.resample_ess
        return ParticleFilter(support, self.config.n_particles, rng=self.rng,
                              ess_threshold=None if ess >= 1.0 else float(ess))

    # --- misspecification ------------------------------------------------------------------
    def _check_misspecification(self, x_prev: NDArray[np.float64], u_prev: float,
                                x: NDArray[np.float64]) -> None:
        """Add the transition to the test; on a rejection note the step and recover."""
        test = self._test
        assert test is not None, "called only with the test on"
        test.add(x_prev, u_prev, x)
        self._n_seen += 1
        support = self.support
        if not test.rejects(self.filter.mean(), support.prior_low, support.prior_high):
            return
        if self._detected_at is None:
            self._detected_at = self._n_seen
        if self.config.misspecification == "recover":
            self._recover()

    def _recover(self) -> None:
        """The test rejected every theta of the support. If some theta of the support
        scaled by ``search_factor`` explains all stored transitions (a truth outside the
        prior), widen the support to cover every theta there that the test does not
        reject; if none does, the parameters changed: forget the transitions before the
        most likely change among the last ``forget_window`` (and widen to what explains
        the rest, if needed), so that the estimators learn from the new theta's data only.
        The estimators restart on the new support from the kept transitions
        (:meth:`_restart_estimators`)."""
        c, test = self.config, self._test
        assert test is not None, "called only with the test on"
        low = self.support.prior_low / c.search_factor
        high = self.support.prior_high * c.search_factor
        box = test.consistent_box(low, high)
        if box is None:
            test.reset(test.transitions[-test.change_point(low, high, c.forget_window):])
            box = test.consistent_box(low, high)
        if box is not None:
            lo = np.minimum(self.support.prior_low, box[0] / SUPPORT_PAD)
            hi = np.maximum(self.support.prior_high, box[1] * SUPPORT_PAD)
            if np.any(lo < self.support.prior_low) or np.any(hi > self.support.prior_high):
                self.support = dataclasses.replace(self.model, mass_bounds=(lo[0], hi[0]),
                                                   length_bounds=(lo[1], hi[1]))
                if self._lqr is not None:  # the table's 9 x 9 grid is too coarse there
                    self._lqr = LazyLqrTable(self.model)
        self._recoveries += 1
        self._restart_estimators(test.transitions)

    def _restart_estimators(self, transitions: NDArray[np.float64]) -> None:
        """Rebuild the estimators on ``self.support`` and replay ``transitions (n, 9)``
        (rows ``x_prev, u, x``); subclasses with more estimators extend this."""
        self.filter = self._new_filter(self.support)
        for row in transitions:
            self._filter_step = self.filter.update(row[:4], float(row[4]), row[5:])

    def _act(self, observation: NDArray[np.float64]) -> float:
        start = time.perf_counter()
        if self.uses_filter and self._previous is not None:
            self._filter_step = self.filter.update(self._previous[0], self._previous[1], observation)
        if self._previous is not None:
            self._observe(self._previous[0], self._previous[1], observation)
            if self._test is not None:
                self._check_misspecification(self._previous[0], self._previous[1], observation)
        near = abs(observation[2] - self.model.target[2]) < self.config.catch_angle
        solver = self._near if near else self._far
        thetas, aggregator = self._scenarios()
        thetas, aggregator, scales, track_start, n_warm = self._constraints(observation, thetas,
                                                                            aggregator, solver)
        if solver.cost.terminal == "lqr":
            p, k = self._lqr_terms(thetas)
        else:
            p, k = np.zeros((len(thetas), 4, 4)), None
        bound = self.model.force_bound
        guesses: tuple[NDArray[np.float64], ...] = ()
        if self.config.restarts and not near:
            guesses = (np.full(self.config.horizon, bound), np.full(self.config.horizon, -bound))
        result = solver.solve(observation, thetas, aggregator, self._plan, p, guesses, scales,
                              track_start)
        plan = result.plan
        if result.failed or not np.all(np.isfinite(plan)):
            self._failures += 1
            plan = np.nan_to_num(np.clip(self._plan, -bound, bound))
        self._plan = self._warm_start(observation, plan, thetas[:n_warm], solver,
                                      None if k is None else k[:n_warm])
        self._previous = (observation, float(np.float32(plan[0])))  # the force as applied
        self._diag = {"solve_time": result.solve_time, "iterations": result.iterations,
                      "evaluations": result.evaluations, "solver_failures": self._failures,
                      "plan_value": result.value, "warm_value": result.warm_value,
                      "mode": "catch" if solver is self._near and self._near is not self._far
                      else "swing", "n_scenarios": len(thetas), "plan": plan,
                      "scenarios": thetas,
                      "step_time": time.perf_counter() - start}
        return float(plan[0])

    def _warm_start(self, x: NDArray[np.float64], plan: NDArray[np.float64],
                    thetas: NDArray[np.float64], solver: Planner,
                    gains: NDArray[np.float64] | None) -> NDArray[np.float64]:
        """Paper eq. 19: ``{v_1, ..., v_{N-1}, v_f}``; ``v_f`` is the LQR law at the
        predicted terminal state (mean scenario) when planning with the LQR terminal cost,
        else 0."""
        v_f = 0.0
        if gains is not None:
            theta = thetas.mean(axis=0)
            x_n = kernels.rollout(x, plan, theta, solver.weights)[-1]
            ref = solver.weights[kernels.W_REF:kernels.W_REF + 4]
            v_f = float(-gains.mean(axis=0) @ (x_n - ref))
            bound = self.model.force_bound
            v_f = min(max(v_f, -bound), bound) if math.isfinite(v_f) else 0.0
        return np.append(plan[1:], v_f)

    def diagnostics(self) -> Diagnostics:
        """After each ``act`` (keys of :class:`~riskmpc.agents.diagnostics.Diagnostics`): solve_time [s], step_time [s] (filter + scenarios + solve),
        iterations, evaluations, solver_failures (cumulative), plan_value, warm_value
        (eq. 20: plan_value <= warm_value), mode ("swing"/"catch"), n_scenarios; for the
        learning agents also estimate (2,) posterior mean, estimate_low/high (2,) the
        bounding box of the level-``level`` credible region, credible_region (object with
        ``.contains``), radius (eps of the set the planner used, see the subclass), ess,
        degenerate; with the misspecification test also misspecified (bool: the test has
        rejected at some step so far), misspecification_step (the first such step, counted
        in transitions, or None), recoveries (how often the support was widened or
        transitions forgotten) and support_low/support_high (2,) the estimators' box."""
        out = cast(Diagnostics, dict(self._diag))
        if self.uses_filter and self._started:
            out["estimate"] = self.filter.mean()
            out.update(self._region_diagnostics())
            low, high = out["credible_region"].bounding_box()
            out["estimate_low"], out["estimate_high"] = np.asarray(low), np.asarray(high)
            if self._filter_step is not None:
                out["ess"] = float(self._filter_step.ess)
                out["degenerate"] = bool(self._filter_step.degenerate)
        if self._test is not None and self._started:
            out.update({"misspecified": self._detected_at is not None,
                        "misspecification_step": self._detected_at, "recoveries": self._recoveries,
                        "support_low": self.support.prior_low, "support_high": self.support.prior_high})
        return out
