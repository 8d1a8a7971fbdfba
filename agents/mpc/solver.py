"""The one MPC solver core: a force plan over N steps, L-BFGS-B with exact gradients.

Decision variables are the planned forces ``u (N,)`` [N] (the paper's parameterised
policy with ``mu(x, v_i) = v_i``), bounded by the model's force bound. The objective aggregates the scenario
costs of :func:`riskmpc.agents.mpc.kernels.plan_costs` with an
:class:`~riskmpc.agents.mpc.aggregation.Aggregator`. The solve starts from the best of
the warm start (paper eq. 19, built by the agent) and any extra initial guesses, and
returns the best point it evaluated, so the returned plan is never worse than the warm
start (paper eq. 20) under either policy, also when stopped by the time budget.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from riskmpc.agents.mpc import kernels, lbfgsb
from riskmpc.agents.mpc.aggregation import Aggregator
from riskmpc.envs.model import CartPoleModel

POLICIES = ("optimal", "suboptimal")
OPTIMAL_TOLERANCE = {"ftol": 1e-12, "gtol": 1e-8}
SUBOPTIMAL_TOLERANCE = {"ftol": 1e-8, "gtol": 1e-6}  # stop early when the warm start is ~optimal
MEMORY = 10  # L-BFGS-B correction pairs (SciPy's maxcor default)
MAX_LINE_SEARCH = 20  # evaluations per line search (SciPy's maxls default)


@dataclass(frozen=True)
class PlanningCost:
    """The cost the planner minimises (the REPORTED cost is always the paper's).

    Attributes:
        terminal: "stage" (paper: V_f = state part of the stage cost), "energy"
            (stage + ``energy_weight * (e - 1)^2``, e the pole energy normalised by m g l,
            with the cart terms scaled by ``cart_weight``) or "lqr" (stage + ``x^T P_s x``;
            the solver is then given ``P_s`` per scenario, see :mod:`.lqr`).
        energy_weight: w_e of the energy-shaping term ("energy" only).
        angle_backoff: the planner tracks ``q_ref = pi - angle_backoff`` [rad].
        angle_margin: the soft constraint ``|q| <= pi`` starts at ``pi - angle_margin`` [rad].
        limit_weight: weight of the squared excess of ``|q|`` over that start.
        cart_weight: "energy" only: the terminal weights of p and p_dot are the stage
            cost's times this factor (keeps the cart from running away while pumping).
        track_margin: on a finite track (``model.track_limit``), the soft constraint
            ``|p| <= track_limit`` starts at ``track_limit - track_margin`` [m].
        track_weight: weight of the squared excess of ``|p|`` over that start [1/m^2];
            unused without a track limit.
    """

    terminal: str = "energy"
    energy_weight: float = 20.0
    angle_backoff: float = 0.0
    angle_margin: float = 0.0
    limit_weight: float = 0.0
    cart_weight: float = 1.0
    track_margin: float = 0.0
    track_weight: float = 0.0

    def weights(self, model: CartPoleModel) -> NDArray[np.float64]:
        """The kernel's weight vector ``(kernels.N_WEIGHTS,)`` for ``model``."""
        w = np.zeros(kernels.N_WEIGHTS)
        w[kernels.W_Q:kernels.W_Q + 4] = model.state_weights
        w[kernels.W_R] = model.control_weight
        w[kernels.W_REF:kernels.W_REF + 4] = model.target
        w[kernels.W_REF + 2] -= self.angle_backoff
        w[kernels.W_QLIM] = math.pi - self.angle_margin
        w[kernels.W_LIM] = self.limit_weight
        if model.track_limit is not None and self.track_weight > 0.0:
            w[kernels.W_PLIM] = max(model.track_limit - self.track_margin, 0.0)
            w[kernels.W_TRACK] = self.track_weight
        w[kernels.W_ENERGY] = self.energy_weight if self.terminal == "energy" else 0.0
        qf = np.array(model.state_weights)
        if self.terminal == "energy":
            qf[:2] *= self.cart_weight
        w[kernels.W_QF:kernels.W_QF + 4] = qf
        w[kernels.W_CART], w[kernels.W_GRAV], w[kernels.W_DT] = (model.cart_mass, model.gravity,
                                                                 model.dt)
        return w


@dataclass
class PlanResult:
    """Outcome of one solve.

    Attributes:
        plan: (N,) forces [N].
        value: objective of ``plan``; warm_value: objective of the warm start (eq. 20:
        value <= warm_value). iterations: L-BFGS-B iterations. evaluations: objective
        evaluations. failed: the solver raised or produced non-finite numbers (the plan
        is then the warm start). solve_time [s].
    """

    plan: NDArray[np.float64]
    value: float
    warm_value: float
    iterations: int
    evaluations: int
    failed: bool
    solve_time: float


class Planner(Protocol):
    """What an MPC agent plans with: a :class:`PlanSolver` or a drop-in for it (the IPOPT peer)."""

    model: CartPoleModel
    horizon: int
    cost: PlanningCost
    weights: NDArray[np.float64]

    def solve(self, x0: NDArray[np.float64], thetas: NDArray[np.float64], aggregator: Aggregator,
              warm: NDArray[np.float64], terminal_p: NDArray[np.float64],
              guesses: tuple[NDArray[np.float64], ...] = (),
              scales: NDArray[np.float64] | None = None,
              track_start: float | None = None) -> PlanResult:
        """As :meth:`PlanSolver.solve`."""
        ...


class PlanSolver:
    """L-BFGS-B over the force plan for one planning cost, horizon and policy.

    Args:
        model: the public model (bounds, dt, weights).
        horizon: N >= 1 steps.
        cost: the planning cost.
        policy: "optimal" (iterate to a tight tolerance, at most ``max_iterations``) or
            "suboptimal" (at most ``max_iterations`` iterations from the warm start, with
            a looser tolerance: few iterations when the shifted plan is nearly optimal).
        max_iterations: L-BFGS-B iteration cap.
        time_budget: wall-clock budget per solve [s] or None (anytime mode).
    """

    def __init__(self, model: CartPoleModel, horizon: int, cost: PlanningCost,
                 policy: str, max_iterations: int, time_budget: float | None) -> None:
        self.model = model
        self.horizon = int(horizon)
        self.cost = cost
        self.weights = cost.weights(model)
        self.policy = policy
        self.max_iterations = int(max_iterations)
        self.time_budget = time_budget
        self._no_grad = np.zeros((0, 0))
        self._no_gains = np.zeros((0, 4))
        self._plain_scales: dict[int, NDArray[np.float64]] = {}
        self._track = (self.weights[kernels.W_PLIM], self.weights[kernels.W_TRACK])
        self._high = np.full(self.horizon, model.force_bound)  # the plan's bounds [N]
        self._low = -self._high

    def scenario_costs(self, x0: NDArray[np.float64], plan: NDArray[np.float64],
                       thetas: NDArray[np.float64], terminal_p: NDArray[np.float64],
                       scales: NDArray[np.float64] | None = None,
                       weights: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Planning costs ``(S,)`` of ``plan (N,)`` from ``x0 (4,)`` for ``thetas (S, 2)``
        (``scales``: see :meth:`solve`; ``weights``: the kernel weights, default the cost's)."""
        return kernels.plan_costs(x0, plan, thetas, self.weights if weights is None else weights,
                                  terminal_p, self._no_grad,
                                  np.ones((len(thetas), 2)) if scales is None else scales)

    def weights_for(self, track_start: float | None) -> NDArray[np.float64]:
        """The kernel weights with the soft track penalty starting at ``|p| = track_start``
        [m] (clipped at 0) instead of the cost's ``track_limit - track_margin``; the cost's
        own weights for None or without a track penalty."""
        if track_start is None or self._track[1] == 0.0:
            return self.weights
        weights = self.weights.copy()
        weights[kernels.W_PLIM] = max(float(track_start), 0.0)
        return weights

    def _limits(self) -> tuple[int, int, float, float, int]:
        """``(maxiter, maxfun, ftol, gtol, maxls)`` of :func:`lbfgsb.iterate` for the policy."""
        tolerance = SUBOPTIMAL_TOLERANCE if self.policy == "suboptimal" else OPTIMAL_TOLERANCE
        return (self.max_iterations, 4 * self.max_iterations + 10, tolerance["ftol"],
                tolerance["gtol"], MAX_LINE_SEARCH)

    def step(self, x0: NDArray[np.float64], thetas: NDArray[np.float64], aggregator: Aggregator,
             warm: NDArray[np.float64], terminal_p: NDArray[np.float64],
             gains: NDArray[np.float64] | None, n_warm: int, restarts: bool,
             scales: NDArray[np.float64] | None = None,
             track_start: float | None = None) -> tuple[PlanResult, NDArray[np.float64]]:
        """An MPC agent's planning step in one compiled call (:func:`lbfgsb.plan_step`):
        :meth:`solve` from ``warm (N,)`` (and, with ``restarts``, the constant plans
        ``+-u_max``), the warm start kept (clipped, NaN as 0) if the solve failed, and the
        next step's warm start (paper eq. 19) from the first ``n_warm`` scenarios and their
        LQR ``gains (S, 4)`` (None: the shifted plan ends with 0). Without a time budget only
        (the anytime mode iterates in :meth:`solve`).

        Returns:
            ``(result, next_warm (N,))``; ``result.failed`` as the agent counts failures.

        Raises:
            ValueError: under a time budget, or with a warm start or ``scales`` of the
                wrong shape (as :meth:`solve`).
        """
        if self.time_budget is not None:
            raise ValueError("PlanSolver.step plans without a time budget; use solve()")
        start = time.perf_counter()
        scales = self._checked(thetas, scales, (("warm", warm),))
        (plan, next_warm, value, warm_value, iterations, evaluations,
         failed) = lbfgsb.plan_step(
            np.asarray(x0, dtype=np.float64), np.asarray(warm, dtype=np.float64), thetas,
            self.weights_for(track_start), terminal_p,
            self._no_gains if gains is None else gains, int(n_warm),
            np.asarray(scales, dtype=np.float64), aggregator.code, aggregator.weights,
            aggregator.smoothing, aggregator.alpha, self.model.force_bound, bool(restarts), MEMORY,
            *self._limits())
        return PlanResult(plan=plan, value=float(value), warm_value=float(warm_value),
                          iterations=int(iterations), evaluations=int(evaluations),
                          failed=bool(failed), solve_time=time.perf_counter() - start), next_warm

    def _checked(self, thetas: NDArray[np.float64], scales: NDArray[np.float64] | None,
                 starts: tuple[tuple[str, NDArray[np.float64]], ...]) -> NDArray[np.float64]:
        """``scales``, or the plain ones ``(S, 2)`` (kept per S) for None, after checking
        its shape and that of every named start plan ``(N,)``.

        Raises:
            ValueError: naming the start or ``scales`` of the wrong shape.
        """
        n = self.horizon
        for name, plan in starts:
            if np.shape(plan) != (n,):
                raise ValueError(f"{name} start must have shape ({n},) (the horizon), "
                                 f"got {np.shape(plan)}")
        if scales is not None:
            if np.shape(scales) != (len(thetas), 2):
                raise ValueError(f"scales must have shape ({len(thetas)}, 2), got {np.shape(scales)}")
            return scales
        ones = self._plain_scales.get(len(thetas))
        if ones is None:
            ones = self._plain_scales[len(thetas)] = np.ones((len(thetas), 2))
        return ones

    def solve(self, x0: NDArray[np.float64], thetas: NDArray[np.float64], aggregator: Aggregator,
              warm: NDArray[np.float64], terminal_p: NDArray[np.float64],
              guesses: tuple[NDArray[np.float64], ...] = (),
              scales: NDArray[np.float64] | None = None,
              track_start: float | None = None) -> PlanResult:
        """Minimise the aggregated cost from ``x0 (4,)`` over ``thetas (S, 2)``.

        ``warm (N,)`` is the warm start; ``guesses`` are further initial plans (restarts):
        the solve starts from the best of them all. ``terminal_p (S, 4, 4)``.
        ``scales (S, 2)``: scenario s's cost is ``a_s`` times its cost without the soft
        constraints plus ``b_s`` times their penalties (None: ones, the plain cost), so
        cost and constraints can be aggregated over the scenarios apart.
        ``track_start`` [m]: where the soft track penalty starts in this solve (a tightened
        track, :meth:`weights_for`).

        Raises:
            ValueError: a warm start or guess is not of shape ``(N,)``, or ``scales`` is
                not of shape ``(S, 2)``.
        """
        start = time.perf_counter()
        bound = self.model.force_bound
        scales = self._checked(thetas, scales, (("warm", warm), *(("guess", g) for g in guesses)))
        weights = self.weights_for(track_start)
        limits = self._limits()
        budget = self.time_budget
        candidates = np.array([warm, *guesses], dtype=np.float64)
        problem, state, values = lbfgsb.solve_plan(
            np.asarray(x0, dtype=np.float64), candidates, thetas, weights, terminal_p,
            np.asarray(scales, dtype=np.float64), aggregator.code, aggregator.weights,
            aggregator.smoothing, aggregator.alpha, bound, MEMORY,
            self.max_iterations if budget is None else 0, *limits)
        status = state.ints[lbfgsb.I_STATUS]
        while budget is not None and status == lbfgsb.RUNNING and \
                time.perf_counter() - start <= budget:  # anytime: an iteration at a time
            status = lbfgsb.iterate(state, problem, 1, *limits)
        warm_value = float(values[0])
        plan, value = state.best.copy(), float(state.floats[lbfgsb.F_BEST])
        failed = not math.isfinite(warm_value) or status == lbfgsb.NOT_FINITE
        if not math.isfinite(value):
            failed = True
            plan, value = np.clip(warm, -bound, bound), warm_value
        return PlanResult(plan=plan, value=value, warm_value=warm_value,
                          iterations=int(state.ints[lbfgsb.I_ITER]),
                          evaluations=len(candidates) + int(state.ints[lbfgsb.I_NFEV]),
                          failed=failed, solve_time=time.perf_counter() - start)
