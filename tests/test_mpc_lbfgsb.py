"""The compiled L-BFGS-B against SciPy's on the planner's own problems, and its contract."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import Bounds, minimize

from riskmpc.agents.mpc import kernels, lbfgsb, solver
from riskmpc.agents.mpc.aggregation import Aggregator
from riskmpc.agents.mpc.solver import PlanningCost, PlanSolver
from riskmpc.envs.model import CartPoleModel

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

MODEL = CartPoleModel()


def planner_problem(seed, kind="max", horizon=8, n_scen=5):
    """One planning step's objective: random state and scenarios, a start partly outside
    the box; as a compiled :class:`lbfgsb.Problem` and as a Python function for SciPy."""
    rng = np.random.default_rng(seed)
    plan = PlanSolver(MODEL, horizon, PlanningCost("energy", 20.0), "optimal", 200, None)
    x0 = rng.normal(size=4) * [0.5, 1.0, 2.0, 2.0]
    thetas = MODEL.sample_prior(rng, n_scen)
    p = np.zeros((n_scen, 4, 4))
    agg = Aggregator(kind, np.full(n_scen, 1.0 / n_scen), smoothing=0.01, alpha=0.3).calibrated(
        plan.scenario_costs(x0, np.zeros(horizon), thetas, p))
    grads = np.empty((n_scen, horizon))
    scales = np.ones((n_scen, 2))
    problem = lbfgsb.Problem(x0, thetas, plan.weights, p, scales, grads, agg.code, agg.weights,
                             agg.tau, agg.alpha)

    def fun(z):
        return agg(kernels.plan_costs(x0, z, thetas, plan.weights, p, grads, scales), grads)

    low = np.full(horizon, -10.0)
    return problem, fun, rng.uniform(-12, 12, horizon), low, -low


def compiled(problem, z0, low, high, maxiter, ftol, gtol, chunk=None):
    state = lbfgsb.start(z0, low, high, problem, 10)
    if chunk is None:
        status = lbfgsb.iterate(state, problem, maxiter, maxiter, 4 * maxiter + 10, ftol, gtol, 20)
    else:
        status = lbfgsb.RUNNING
        while status == lbfgsb.RUNNING:
            status = lbfgsb.iterate(state, problem, chunk, maxiter, 4 * maxiter + 10, ftol, gtol,
                                    20)
    return state, status


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("kind", ["max", "cvar", "mean"])
@pytest.mark.parametrize("maxiter, tolerance", [(15, solver.SUBOPTIMAL_TOLERANCE),
                                                (200, solver.OPTIMAL_TOLERANCE)])
def test_reaches_scipys_objective_on_planner_problems(seed, kind, maxiter, tolerance):
    problem, fun, z0, low, high = planner_problem(seed, kind)
    state, status = compiled(problem, z0, low, high, maxiter, **tolerance)
    ref = minimize(fun, np.clip(z0, low, high), jac=True, method="L-BFGS-B",
                   bounds=Bounds(low, high),
                   options={"maxiter": maxiter, "maxfun": 4 * maxiter + 10, **tolerance})
    best = state.floats[lbfgsb.F_BEST]
    assert status != lbfgsb.RUNNING and np.all(np.abs(state.best) <= 10.0)
    assert best <= ref.fun + 1e-9 * abs(ref.fun)
    assert best == pytest.approx(fun(state.best)[0], rel=0, abs=0)  # the best point's own value
    assert state.ints[lbfgsb.I_ITER] <= maxiter


@pytest.mark.parametrize("seed", range(4))
def test_a_converged_solve_satisfies_the_box_kkt_conditions(seed):
    problem, fun, z0, low, high = planner_problem(seed, "max")
    state, status = compiled(problem, z0, low, high, 2000, ftol=0.0, gtol=1e-7)
    x = state.x
    g = fun(x)[1]
    projected = np.where(g < 0, np.maximum(x - high, g), np.minimum(x - low, g))
    assert status == lbfgsb.CONVERGED_GRADIENT
    assert np.max(np.abs(projected)) <= 1e-7
    np.testing.assert_array_equal(x, np.clip(x, low, high))


@pytest.mark.parametrize("chunk", [1, 3])
def test_a_solve_run_in_chunks_is_the_same_solve(chunk):
    problem, _, z0, low, high = planner_problem(11, "cvar")
    whole, status = compiled(problem, z0, low, high, 40, **solver.OPTIMAL_TOLERANCE)
    parts, status_parts = compiled(problem, z0, low, high, 40, chunk=chunk,
                                   **solver.OPTIMAL_TOLERANCE)
    assert status == status_parts
    for a, b in zip(whole, parts, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_start_outside_the_box_is_clipped_and_counts_one_evaluation():
    problem, fun, z0, low, high = planner_problem(2)
    state = lbfgsb.start(z0, low, high, problem, 10)
    np.testing.assert_array_equal(state.x, np.clip(z0, low, high))
    assert state.ints[lbfgsb.I_NFEV] == 1 and state.floats[lbfgsb.F_VALUE] == fun(state.x)[0]


def test_a_non_finite_objective_stops_the_solve():
    problem, _, z0, low, high = planner_problem(0)
    weights = problem.weights.copy()
    weights[kernels.W_Q] = np.nan
    state, status = compiled(problem._replace(weights=weights), z0, low, high, 20,
                             **solver.OPTIMAL_TOLERANCE)
    assert status == lbfgsb.NOT_FINITE and state.ints[lbfgsb.I_ITER] == 0
    assert state.floats[lbfgsb.F_BEST] == np.inf
