"""The peer: the risk-averse planning problem in CasADi, solved by IPOPT (``bench`` extra).

The same problem as the risk-averse agent's, written as an epigraph NLP over the plan
``u (N,)`` [N] and one extra variable ``t``,

    min_{u, t} t   s.t.   J_s(u) <= t  (s = 1..S),   |u_i| <= force bound,     (paper eq. 16)

with ``J_s`` exactly :func:`riskmpc.agents.mpc.kernels.plan_costs`' scenario cost: the same
RK4 (:func:`riskmpc.envs.dynamics.rk4_components` evaluated on CasADi symbols), the same
weight vector ``weights (kernels.N_WEIGHTS,)``, terminal cost (energy shaping and per-scenario
``P_s``) and soft angle penalty. The only difference to our solver is the max: IPOPT takes
the exact worst case, ours its log-sum-exp smoothing (``max <= smax <= max + tau log S``).

IPOPT runs with a limited-memory Hessian by default (``hessian="exact"`` for CasADi's
symbolic one). One NLP is built per ``(N, S)`` (and IPOPT options) with ``x0``, ``thetas``, ``weights`` and
``P`` as CasADi parameters, so a control step only calls the solver.
:class:`RiskAverseIpoptMPC` is the risk-averse agent with its two :class:`PlanSolver` s
swapped for :class:`IpoptPlanSolver` s: same filter, ambiguity set, scenarios, warm start
(eq. 19) and restarts.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from riskmpc.agents.config import ConfigSection, check_choice, check_int, check_number
from riskmpc.agents.diagnostics import AgentTraits
from riskmpc.agents.estimation.estimator import AmbiguityConfig, FilterConfig, MisspecificationConfig
from riskmpc.agents.mpc import kernels
from riskmpc.agents.mpc.agent import PlanningConfig, ScenarioConfig
from riskmpc.agents.mpc.aggregation import Aggregator
from riskmpc.agents.mpc.solver import Planner, PlanningCost, PlanResult
from riskmpc.agents.mpc.variants import RiskAverseMPC
from riskmpc.envs import dynamics
from riskmpc.envs.model import CartPoleModel


def _casadi() -> Any:
    try:
        import casadi
    except ImportError as error:  # pragma: no cover - depends on the environment
        raise ImportError("the CasADi/IPOPT peer needs casadi: pip install 'riskmpc[bench]'") from error
    return casadi


def _state_cost(ca: Any, x: Any, w: Any, diag: int) -> Any:
    """``(x - x_ref)^T diag(w[diag:diag+4]) (x - x_ref)`` plus the soft angle penalty."""
    cost = 0
    for n in range(4):
        cost += w[diag + n] * (x[n] - w[kernels.W_REF + n]) ** 2
    cost += w[kernels.W_LIM] * ca.fmax(0, ca.fabs(x[2]) - w[kernels.W_QLIM]) ** 2
    return cost + w[kernels.W_TRACK] * ca.fmax(0, ca.fabs(x[0]) - w[kernels.W_PLIM]) ** 2


def scenario_cost(ca: Any, x0: Any, u: Any, theta: Any, w: Any, p: Any) -> Any:
    """Symbolic ``J_s(u)`` of ``kernels.plan_costs`` for one scenario.

    Args:
        ca: the casadi module. x0: (4,) [m, m/s, rad, rad/s]. u: (N,) [N].
        theta: (2,) [kg, m]. w: (kernels.N_WEIGHTS,) weights. p: (4, 4) terminal quadratic.
    """
    M, g, dt = w[kernels.W_CART], w[kernels.W_GRAV], w[kernels.W_DT]
    x = (x0[0], x0[1], x0[2], x0[3])
    total = 0
    for i in range(u.shape[0]):
        total += _state_cost(ca, x, w, kernels.W_Q) + w[kernels.W_R] * u[i] ** 2
        x = dynamics.rk4_components(*x, u[i], theta[0], theta[1], dt, M, g, ca.sin, ca.cos,
                                    dynamics.accelerations)
    total += _state_cost(ca, x, w, kernels.W_QF)
    energy = theta[1] * x[3] ** 2 / (2 * g) - ca.cos(x[2])
    total += w[kernels.W_ENERGY] * (energy - 1) ** 2
    d = ca.vertcat(*[x[n] - w[kernels.W_REF + n] for n in range(4)])
    return total + ca.dot(d, ca.mtimes(p, d))


def pack_parameters(x0: NDArray[np.float64], thetas: NDArray[np.float64], weights: NDArray[np.float64],
                    terminal_p: NDArray[np.float64]) -> NDArray[np.float64]:
    """The NLP's parameter vector ``(4 + 2 S + N_WEIGHTS + 16 S,)``: x0, thetas, weights, P."""
    return np.concatenate([np.asarray(x0, float).ravel(), np.asarray(thetas, float).ravel(),
                           np.asarray(weights, float).ravel(), np.asarray(terminal_p, float).ravel()])


@dataclasses.dataclass(frozen=True)
class EpigraphNLP:
    """The built problem for one ``(N, S)``.

    Attributes:
        horizon: N. n_scenarios: S.
        solver: ``casadi.nlpsol`` over ``[u (N,), t]`` with parameters :func:`pack_parameters`
            and constraints ``J_s(u) - t <= 0 (S,)``.
        costs: ``casadi.Function`` ``(u (N,), params) -> J (S,)``, the same expression.
    """

    horizon: int
    n_scenarios: int
    solver: Any
    costs: Any


HESSIANS = ("limited-memory", "exact")


def build_epigraph_nlp(horizon: int, n_scenarios: int, max_iter: int = 200, tol: float = 1e-8,
                       hessian: str = "limited-memory") -> EpigraphNLP:
    """Build (once, cached) the IPOPT epigraph NLP for horizon N and S scenarios.

    ``max_iter`` and ``tol`` are IPOPT's iteration cap and convergence tolerance;
    ``hessian`` its ``hessian_approximation``: "exact" (IPOPT's default, CasADi's symbolic
    Hessian of the Lagrangian) or "limited-memory" (L-BFGS; reaches the same optima on
    these problems and is faster here, as the exact Hessian's expression is ~35x larger
    than the constraint Jacobian's for N = 15, S = 9).
    """
    if hessian not in HESSIANS:
        raise ValueError(f"hessian must be one of {HESSIANS}, got {hessian!r}")
    return _build(int(horizon), int(n_scenarios), int(max_iter), float(tol), hessian)


@functools.lru_cache(maxsize=16)
def _build(n: int, s: int, max_iter: int, tol: float, hessian: str) -> EpigraphNLP:
    ca = _casadi()
    u, t = ca.SX.sym("u", n), ca.SX.sym("t")
    x0, thetas = ca.SX.sym("x0", 4), ca.SX.sym("thetas", 2 * s)
    w, p = ca.SX.sym("w", kernels.N_WEIGHTS), ca.SX.sym("P", 16 * s)
    costs = []
    for k in range(s):
        # row-major (4, 4) block of P: the quadratic form does not depend on the order
        p_k = ca.reshape(p[16 * k:16 * (k + 1)], 4, 4)
        costs.append(scenario_cost(ca, x0, u, thetas[2 * k:2 * k + 2], w, p_k))
    costs = ca.vertcat(*costs)
    params = ca.vertcat(x0, thetas, w, p)
    options = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False,
               "ipopt.max_iter": max_iter, "ipopt.tol": tol,
               "ipopt.hessian_approximation": hessian}
    solver = ca.nlpsol("peer", "ipopt", {"x": ca.vertcat(u, t), "p": params, "f": t,
                                          "g": costs - t}, options)
    return EpigraphNLP(n, s, solver, ca.Function("costs", [u, params], [costs]))


class IpoptPlanSolver:
    """Drop-in for :class:`PlanSolver` (same ``solve`` signature and result) using IPOPT.

    Minimises the exact worst case ``max_s J_s``; the aggregator must be a "max". The
    solve starts from the best (by ``max_s J_s``) of the warm start and the guesses, and
    returns that start if IPOPT ends worse or non-finite (paper eq. 20).

    Args:
        model: the public model. horizon: N. cost: the planning cost.
        max_iter, tol, hessian: IPOPT's iteration cap, tolerance and Hessian
            (see :func:`build_epigraph_nlp`).
    """

    def __init__(self, model: CartPoleModel, horizon: int, cost: PlanningCost,
                 max_iter: int = 200, tol: float = 1e-8, hessian: str = "limited-memory") -> None:
        self.model = model
        self.horizon = int(horizon)
        self.cost = cost
        self.weights = cost.weights(model)
        self.max_iter, self.tol, self.hessian = int(max_iter), float(tol), hessian
        _casadi()  # fail here, naming the extra, rather than at the first solve
        self._no_grad = np.zeros((0, 0))

    def worst_case(self, x0: NDArray[np.float64], plan: NDArray[np.float64],
                   thetas: NDArray[np.float64], terminal_p: NDArray[np.float64]) -> float:
        """``max_s J_s(plan)`` by the compiled kernel."""
        return float(kernels.plan_costs(x0, plan, thetas, self.weights, terminal_p, self._no_grad,
                                        np.ones((len(thetas), 2))).max())

    def solve(self, x0: NDArray[np.float64], thetas: NDArray[np.float64], aggregator: Aggregator,
              warm: NDArray[np.float64], terminal_p: NDArray[np.float64],
              guesses: tuple[NDArray[np.float64], ...] = (),
              scales: NDArray[np.float64] | None = None,
              track_start: float | None = None) -> PlanResult:
        """As :meth:`PlanSolver.solve`; ``value`` and ``warm_value`` are exact maxima. The
        paper's worst case of cost and constraints together only: ``scales`` and
        ``track_start`` must be None."""
        if scales is not None or track_start is not None:
            raise ValueError("the IPOPT peer solves the paper's worst case of cost and "
                             "constraints together: use risk-averse-ipopt with hedge = "
                             "'paper' and no track_backoff")
        if aggregator.kind != "max":
            raise ValueError(f"the IPOPT peer solves worst-case (max) problems only, got an "
                             f"aggregator of kind {aggregator.kind!r}; use it for risk-averse")
        start = time.perf_counter()
        bound = self.model.force_bound
        starts = [np.clip(plan, -bound, bound) for plan in (warm, *guesses)]
        values = [self.worst_case(x0, plan, thetas, terminal_p) for plan in starts]
        values = [v if math.isfinite(v) else math.inf for v in values]
        warm_value = values[0]
        best = int(np.argmin(values))
        nlp = build_epigraph_nlp(self.horizon, len(thetas), self.max_iter, self.tol, self.hessian)
        n = self.horizon
        failed, iterations, plan, value = False, 0, starts[best], values[best]
        try:
            if not math.isfinite(value):
                raise RuntimeError("no finite start: the epigraph variable t has no initial value")
            out = nlp.solver(x0=np.append(starts[best], values[best]),
                             p=pack_parameters(x0, thetas, self.weights, terminal_p),
                             lbx=np.append(np.full(n, -bound), -np.inf),
                             ubx=np.append(np.full(n, bound), np.inf), ubg=0.0)
            iterations = int(nlp.solver.stats()["iter_count"])
            candidate = np.clip(np.asarray(out["x"]).ravel()[:n], -bound, bound)
            candidate_value = self.worst_case(x0, candidate, thetas, terminal_p)
            if math.isfinite(candidate_value) and candidate_value < value:
                plan, value = candidate, candidate_value
        except RuntimeError:
            failed = True
        failed = failed or not math.isfinite(warm_value)
        return PlanResult(plan=plan.copy(), value=value, warm_value=warm_value,
                          iterations=iterations, evaluations=len(starts), failed=failed,
                          solve_time=time.perf_counter() - start)


@dataclasses.dataclass(frozen=True)
class IpoptConfig(ConfigSection):
    """IPOPT's ``ipopt_max_iter``, ``ipopt_tol`` and ``ipopt_hessian`` (see
    :func:`build_epigraph_nlp`)."""

    ipopt_max_iter: int = 200
    ipopt_tol: float = 1e-8
    ipopt_hessian: str = "limited-memory"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_int(self, "ipopt_max_iter")
        check_number(self, "ipopt_tol", 0.0, 1.0, open_low=True, open_high=True)
        check_choice(self, "ipopt_hessian", HESSIANS)


class RiskAverseIpoptMPC(RiskAverseMPC):
    """:class:`RiskAverseMPC` whose plan is solved by IPOPT (the exact max) instead of
    L-BFGS-B: filter, ambiguity set, scenarios, terminal cost and warm start unchanged."""

    uses_blas = True  # IPOPT and its linear solvers

    name = "risk-averse-ipopt"
    # not in a preset's "all": a benchmark peer, slower than risk-averse (docs/performance.md),
    # needs CasADi
    traits = AgentTraits(benchmark_peer=True)

    @dataclasses.dataclass(frozen=True)
    class Config(PlanningConfig, FilterConfig, MisspecificationConfig, ScenarioConfig,
                 AmbiguityConfig, IpoptConfig):
        """Risk-averse's keys but L-BFGS-B's (``policy``, ``max_iterations``,
        ``catch_iterations``, ``time_budget``, ``smoothing``): IPOPT solves the exact max;
        and the paper's hedge only (the worst case of cost and constraints together), so
        no ``hedge``, ``track_backoff`` or ``constraint_scenarios``; plus IPOPT's
        :class:`IpoptConfig`."""

        # what the shared agent code reads, fixed here (not config keys)
        policy: str = dataclasses.field(default="optimal", init=False)
        max_iterations: int = dataclasses.field(default=1, init=False)
        catch_iterations: int = dataclasses.field(default=1, init=False)
        time_budget: float | None = dataclasses.field(default=None, init=False)
        smoothing: float = dataclasses.field(default=0.05, init=False)
        hedge: str = dataclasses.field(default="paper", init=False)
        track_backoff: float = dataclasses.field(default=0.0, init=False)
        constraint_scenarios: int = dataclasses.field(default=0, init=False)

    def __init__(self, model: CartPoleModel, **config: Any) -> None:
        super().__init__(model, **config)
        far = self._peer(self._far)
        self._near = far if self._near is self._far else self._peer(self._near)
        self._far = far

    def _peer(self, solver: Planner) -> IpoptPlanSolver:
        c = self.config
        return IpoptPlanSolver(solver.model, solver.horizon, solver.cost, c.ipopt_max_iter,
                               c.ipopt_tol, c.ipopt_hessian)
