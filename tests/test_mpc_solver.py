"""The solver core: LQR agreement near the upright, the sub-optimal policy's monotone
improvement (paper eq. 20), the anytime budget and the fallback on a failed solve."""

from __future__ import annotations

import math

import numpy as np
import pytest

from riskmpc.agents.mpc.aggregation import Aggregator
from riskmpc.agents.mpc.lqr import discrete_lqr, lqr_table
from riskmpc.agents.mpc.solver import PlanningCost, PlanSolver
from riskmpc.envs.model import CartPoleModel

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

MODEL = CartPoleModel()
THETA = np.array([[0.2, 0.5]])
TARGET = np.array(MODEL.target)


@pytest.mark.parametrize("dx", [[0.02, 0.0, 0.01, 0.0], [0.0, -0.05, 0.0, 0.03],
                                [-0.01, 0.02, -0.008, -0.02]])
def test_long_horizon_lqr_terminal_applies_the_lqr_action(dx):
    p, k = discrete_lqr(MODEL, THETA[0])
    solver = PlanSolver(MODEL, 30, PlanningCost("lqr"), "optimal", 200, None)
    x0 = TARGET + np.array(dx)
    result = solver.solve(x0, THETA, Aggregator("mean", np.ones(1)), np.zeros(30), p[None])
    u_lqr = -k @ (x0 - TARGET)
    assert abs(result.plan[0] - u_lqr) <= 0.03 * abs(u_lqr)


def test_batched_riccati_equals_scipy_solve_discrete_are():
    from scipy.linalg import expm, solve_discrete_are

    from riskmpc.agents.mpc.lqr import discrete_lqr_batch
    from riskmpc.envs.dynamics import upright_linearization

    thetas = MODEL.sample_prior(np.random.default_rng(0), 12)
    p, k = discrete_lqr_batch(MODEL, thetas)
    q, r = np.diag(MODEL.state_weights), np.array([[MODEL.control_weight]])
    for theta, pb, kb in zip(thetas, p, k, strict=True):
        a, b = upright_linearization(theta)
        phi = expm(np.block([[a, b[:, None]], [np.zeros((1, 5))]]) * MODEL.dt)
        ad, bd = phi[:4, :4], phi[:4, 4:]
        pe = solve_discrete_are(ad, bd, q, r)
        ke = np.linalg.solve(r + bd.T @ pe @ bd, bd.T @ pe @ ad)[0]
        np.testing.assert_allclose(pb, pe, rtol=1e-10, atol=1e-10 * np.abs(pe).max())
        np.testing.assert_allclose(kb, ke, rtol=1e-10)


def test_lqr_table_matches_exact_riccati_on_its_grid_and_between():
    table = lqr_table(MODEL)
    thetas = np.array([[0.05, 0.25], [0.5, 1.0], [0.2, 0.5], [0.33, 0.71]])
    p, k = table.lookup(thetas)
    for theta, pt, kt in zip(thetas, p, k, strict=True):
        pe, ke = discrete_lqr(MODEL, theta)
        np.testing.assert_allclose(kt, ke, rtol=0.03)
        np.testing.assert_allclose(pt, pe, rtol=0.05, atol=1e-3 * np.abs(pe).max())


@pytest.mark.parametrize("kind", ["mean", "max", "cvar"])
@pytest.mark.parametrize("seed", range(3))
def test_suboptimal_policy_never_worse_than_warm_start(kind, seed):
    rng = np.random.default_rng(seed)
    thetas = MODEL.sample_prior(rng, 5)
    agg = Aggregator(kind, np.full(5, 0.2), alpha=0.4)
    solver = PlanSolver(MODEL, 10, PlanningCost("energy", 100.0), "suboptimal", 2, None)
    x0 = np.array([0.0, 0.0, rng.uniform(0, 3), rng.uniform(-3, 3)])
    warm = rng.uniform(-10, 10, 10)
    result = solver.solve(x0, thetas, agg, warm, np.zeros((5, 4, 4)))
    assert result.value <= result.warm_value
    assert result.iterations <= 2 and not result.failed
    # the reported value is the objective of the returned plan
    costs = solver.scenario_costs(x0, result.plan, thetas, np.zeros((5, 4, 4)))
    calibrated = agg.calibrated(solver.scenario_costs(x0, warm, thetas, np.zeros((5, 4, 4))))
    value, _ = calibrated(costs, np.zeros((5, 10)))
    assert value == pytest.approx(result.value, rel=1e-12)
    # more iterations improve further (or stay)
    longer = PlanSolver(MODEL, 10, PlanningCost("energy", 100.0), "optimal", 100, None)
    assert longer.solve(x0, thetas, agg, warm, np.zeros((5, 4, 4))).value <= result.value + 1e-9


def test_restart_guesses_only_help_and_plan_respects_bounds():
    solver = PlanSolver(MODEL, 10, PlanningCost("energy", 300.0), "suboptimal", 1, None)
    x0 = np.zeros(4)
    agg = Aggregator("mean", np.ones(1))
    plain = solver.solve(x0, THETA, agg, np.zeros(10), np.zeros((1, 4, 4)))
    guessed = solver.solve(x0, THETA, agg, np.zeros(10), np.zeros((1, 4, 4)),
                           (np.full(10, 10.0), np.full(10, -10.0)))
    assert guessed.warm_value == plain.warm_value
    assert guessed.value <= guessed.warm_value
    assert np.all(np.abs(guessed.plan) <= MODEL.force_bound)


def test_time_budget_stops_early_and_keeps_the_best_point():
    solver = PlanSolver(MODEL, 40, PlanningCost("energy", 300.0), "optimal", 10_000, 1e-9)
    guesses = (np.full(40, 10.0), np.full(40, -10.0))
    result = solver.solve(np.zeros(4), THETA, Aggregator("mean", np.ones(1)), np.full(40, 3.0),
                          np.zeros((1, 4, 4)), guesses)
    assert result.evaluations == 4 and result.iterations == 0 and not result.failed
    assert result.value <= result.warm_value


def test_non_finite_objective_is_a_failure_returning_the_warm_start():
    cost = PlanningCost("stage")
    solver = PlanSolver(MODEL, 5, cost, "optimal", 20, None)
    solver.weights[0] = math.nan
    warm = np.linspace(-1, 1, 5)
    result = solver.solve(np.zeros(4), THETA, Aggregator("mean", np.ones(1)), warm,
                          np.zeros((1, 4, 4)))
    assert result.failed
    np.testing.assert_array_equal(result.plan, warm)


def test_a_warm_start_or_guess_of_the_wrong_length_raises():
    solver = PlanSolver(MODEL, 5, PlanningCost("stage"), "optimal", 20, None)
    agg, p = Aggregator("mean", np.ones(1)), np.zeros((1, 4, 4))
    with pytest.raises(ValueError, match=r"warm start must have shape \(5,\).*\(4,\)"):
        solver.solve(np.zeros(4), THETA, agg, np.zeros(4), p)
    with pytest.raises(ValueError, match=r"guess start must have shape \(5,\)"):
        solver.solve(np.zeros(4), THETA, agg, np.zeros(5), p, (np.zeros(6),))
    with pytest.raises(ValueError, match=r"warm start must have shape \(5,\).*\(4,\)"):
        solver.step(np.zeros(4), THETA, agg, np.zeros(4), p, None, 1, False)
    with pytest.raises(ValueError, match=r"scales must have shape \(1, 2\)"):
        solver.step(np.zeros(4), THETA, agg, np.zeros(5), p, None, 1, False, np.ones((2, 2)))


@pytest.mark.parametrize("kind, alpha, message", [("worst", 1.0, "kind must be one of"),
                                                  ("cvar", 0.0, "alpha must lie in")])
def test_aggregator_is_validated_when_built(kind, alpha, message):
    with pytest.raises(ValueError, match=message):
        Aggregator(kind, np.ones(1), alpha=alpha)


def _composed_step(solver, x0, thetas, agg, warm, p, gains, n_warm, restarts):
    """What an MPC agent did before the step was one compiled call: solve, fall back to
    the warm start (clipped, NaN as 0) on a failure, then the eq. 19 warm start."""
    from riskmpc.agents.mpc import kernels

    bound = MODEL.force_bound
    guesses = (np.full(len(warm), bound), np.full(len(warm), -bound)) if restarts else ()
    result = solver.solve(x0, thetas, agg, warm, p, guesses)
    plan, failed = result.plan, result.failed or not np.all(np.isfinite(result.plan))
    if failed:
        plan = np.nan_to_num(np.clip(warm, -bound, bound))
    nxt = (np.append(plan[1:], 0.0) if gains is None else
           kernels.shifted_plan(x0, plan, thetas[:n_warm], solver.weights, gains[:n_warm], bound))
    return result, plan, failed, nxt


@pytest.mark.parametrize("case", ["lqr-one", "energy-five", "restarts", "nan-warm", "nan-cost"])
def test_the_compiled_step_is_solve_fallback_and_warm_start(case):
    """``PlanSolver.step`` (one compiled call) gives the bits of the Python composition it
    replaced: the solve with its restarts, the fallback on a failure, the next warm start."""
    rng = np.random.default_rng(3)
    terminal = "lqr" if case == "lqr-one" else "energy"
    solver = PlanSolver(MODEL, 12, PlanningCost(terminal, 300.0), "suboptimal", 15, None)
    thetas = THETA if case == "lqr-one" else np.column_stack([rng.uniform(0.05, 0.5, 5),
                                                              rng.uniform(0.25, 1.0, 5)])
    agg = (Aggregator("mean", np.ones(1)) if len(thetas) == 1
           else Aggregator("max", np.full(5, 0.2), smoothing=0.01))
    if terminal == "lqr":
        p, gains = lqr_table(MODEL).lookup(thetas)
    else:
        p, gains = np.zeros((len(thetas), 4, 4)), None
    warm = rng.uniform(-5, 5, 12)
    if case == "nan-warm":
        warm[3] = math.nan
    if case == "nan-cost":
        solver.weights[0] = math.nan
    x0 = np.array([0.1, -0.2, 2.5, 0.4])
    restarts = case in ("restarts", "energy-five")
    result, nxt = solver.step(x0, thetas, agg, warm, p, gains, len(thetas), restarts)
    ref, plan, failed, ref_next = _composed_step(solver, x0, thetas, agg, warm, p, gains,
                                                 len(thetas), restarts)
    assert result.failed == failed == (case.startswith("nan"))
    np.testing.assert_array_equal(result.plan, plan)
    np.testing.assert_array_equal(nxt, ref_next)
    assert (result.iterations, result.evaluations) == (ref.iterations, ref.evaluations)
    assert math.isnan(result.value) == math.isnan(ref.value)
    if not failed:
        assert result.value == ref.value and result.warm_value == ref.warm_value


def test_the_compiled_step_refuses_the_anytime_mode():
    solver = PlanSolver(MODEL, 5, PlanningCost("stage"), "optimal", 20, 0.01)
    with pytest.raises(ValueError, match="time budget"):
        solver.step(np.zeros(4), THETA, Aggregator("mean", np.ones(1)), np.zeros(5),
                    np.zeros((1, 4, 4)), None, 1, False)
