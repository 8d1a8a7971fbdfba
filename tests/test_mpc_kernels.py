"""The compiled planning kernel against the NumPy dynamics, and its adjoint gradient
against central finite differences; the aggregators against their definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from riskmpc.agents.mpc import kernels
from riskmpc.agents.mpc.aggregation import Aggregator
from riskmpc.agents.mpc.lqr import discrete_lqr
from riskmpc.agents.mpc.solver import PlanningCost
from riskmpc.envs.model import CartPoleModel

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

MODEL = CartPoleModel(track_limit=0.2)  # a track the random plans leave: its penalty is tested
NO_GRAD = np.zeros((0, 0))


def weights(terminal: str = "energy") -> np.ndarray:
    cost = PlanningCost(terminal, energy_weight=50.0, angle_backoff=0.05, angle_margin=0.2,
                        limit_weight=30.0, cart_weight=3.0, track_margin=0.05, track_weight=80.0)
    return cost.weights(MODEL)


def problem(seed: int, n: int = 12, s: int = 5):
    rng = np.random.default_rng(seed)
    x0 = np.array([0.3, -0.5, rng.uniform(2.5, 3.6), rng.uniform(-2, 2)])
    u = rng.uniform(-10, 10, n)
    thetas = MODEL.sample_prior(rng, s)
    p = np.stack([discrete_lqr(MODEL, t)[0] for t in thetas])
    return x0, u, thetas, p


def reference_cost(x0, u, theta, w, p):
    """The planning cost written with the NumPy model: stage + terminal."""
    ref = w[kernels.W_REF:kernels.W_REF + 4]
    q, qf = w[kernels.W_Q:kernels.W_Q + 4], w[kernels.W_QF:kernels.W_QF + 4]

    def limit(x):
        return (w[kernels.W_LIM] * max(0.0, abs(x[2]) - w[kernels.W_QLIM]) ** 2
                + w[kernels.W_TRACK] * max(0.0, abs(x[0]) - w[kernels.W_PLIM]) ** 2)

    x, total = np.array(x0), 0.0
    for ui in u:
        total += q @ (x - ref) ** 2 + w[kernels.W_R] * ui ** 2 + limit(x)
        x = MODEL.step(x, ui, theta)
    e = theta[1] * x[3] ** 2 / (2 * MODEL.gravity) - math.cos(x[2])
    d = x - ref
    return total + qf @ d ** 2 + limit(x) + w[kernels.W_ENERGY] * (e - 1) ** 2 + d @ p @ d


@pytest.mark.parametrize("seed", range(3))
def test_rollout_equals_numpy_dynamics(seed):
    x0, u, thetas, _ = problem(seed)
    xs = kernels.rollout(x0, u, thetas[0], weights())
    x = x0
    for i, ui in enumerate(u):
        x = MODEL.step(x, ui, thetas[0])
        np.testing.assert_allclose(xs[i + 1], x, rtol=1e-12, atol=1e-12)


def test_the_track_penalty_is_active_in_these_problems_and_off_without_a_track():
    x0, u, thetas, p = problem(0)
    xs = kernels.rollout(x0, u, thetas[0], weights())
    assert np.max(np.abs(xs[:, 0])) > 0.15 > np.min(np.abs(xs[:, 0]))  # both sides of its start
    w = weights()
    assert w[kernels.W_PLIM] == pytest.approx(0.15) and w[kernels.W_TRACK] == 80.0
    free = PlanningCost("energy", track_weight=80.0).weights(CartPoleModel())
    assert free[kernels.W_TRACK] == 0.0  # an unbounded track: no penalty
    off = w.copy()
    off[kernels.W_TRACK] = 0.0
    assert np.all(kernels.plan_costs(x0, u, thetas, w, p, NO_GRAD, np.ones((len(thetas), 2)))
                  > kernels.plan_costs(x0, u, thetas, off, p, NO_GRAD, np.ones((len(thetas), 2))))


@pytest.mark.parametrize("terminal", ["stage", "energy", "lqr"])
def test_costs_equal_numpy_reference(terminal):
    x0, u, thetas, p = problem(1)
    p = p if terminal == "lqr" else np.zeros_like(p)
    w = weights(terminal)
    got = kernels.plan_costs(x0, u, thetas, w, p, NO_GRAD, np.ones((len(thetas), 2)))
    want = [reference_cost(x0, u, t, w, ps) for t, ps in zip(thetas, p, strict=True)]
    np.testing.assert_allclose(got, want, rtol=1e-11)


@pytest.mark.parametrize("seed", range(4))
def test_adjoint_gradient_matches_finite_differences(seed):
    x0, u, thetas, p = problem(seed)
    w = weights("energy")
    grad = np.empty((len(thetas), len(u)))
    kernels.plan_costs(x0, u, thetas, w, p, grad, np.ones((len(thetas), 2)))
    h = 1e-6
    fd = np.empty_like(grad)
    for i in range(len(u)):
        up, um = u.copy(), u.copy()
        up[i] += h
        um[i] -= h
        fd[:, i] = (kernels.plan_costs(x0, up, thetas, w, p, NO_GRAD, np.ones((len(thetas), 2)))
                    - kernels.plan_costs(x0, um, thetas, w, p, NO_GRAD, np.ones((len(thetas), 2)))) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def aggregators(s: int):
    uniform = np.full(s, 1.0 / s)
    return {"mean": Aggregator("mean", uniform, tau=0.0),
            "max": Aggregator("max", uniform, tau=0.7),
            "cvar": Aggregator("cvar", uniform, alpha=0.3, tau=0.7)}


@pytest.mark.parametrize("kind", ["mean", "max", "cvar"])
def test_aggregated_gradient_matches_finite_differences(kind):
    x0, u, thetas, p = problem(5)
    w = weights("energy")
    agg = aggregators(len(thetas))[kind]

    def objective(z):
        grads = np.empty((len(thetas), len(u)))
        costs = kernels.plan_costs(x0, z, thetas, w, p, grads, np.ones((len(thetas), 2)))
        return agg(costs, grads)

    _, grad = objective(u)
    h = 1e-6
    fd = np.array([(objective(u + h * e)[0] - objective(u - h * e)[0]) / (2 * h)
                   for e in np.eye(len(u))])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_worst_case_bounds_mean_and_smoothing_error():
    rng = np.random.default_rng(0)
    for _ in range(50):
        costs = rng.uniform(0, 100, 9)
        grads = np.zeros((9, 3))
        agg = aggregators(9)
        mean = agg["mean"](costs, grads)[0]
        smax = agg["max"](costs, grads)[0]
        cvar = agg["cvar"](costs, grads)[0]
        assert mean <= smax
        assert costs.max() <= smax <= costs.max() + 0.7 * math.log(9) + 1e-12
        # exact CVaR_0.3 of 9 equally likely costs: mean of the worst 2.7 of them
        top = np.sort(costs)[::-1]
        exact = (top[0] + top[1] + 0.7 * top[2]) / 2.7
        assert exact - 1e-9 <= cvar <= exact + 0.7 * math.log(2) / 0.3 + 1e-9
        assert mean - 1e-9 <= exact <= costs.max() + 1e-9


@pytest.mark.parametrize("alpha", [0.05, 0.2, 0.3, 1.0])
def test_cvar_objective_is_the_minimum_over_its_threshold(alpha):
    """The smoothed CVaR is ``min_t t + E[tau softplus((J - t) / tau)] / alpha``, taken
    inside the objective: it equals a bounded scalar minimisation over t, and the plan's
    gradient is the envelope gradient (d/dt vanishes at the optimum)."""
    from scipy.optimize import minimize_scalar

    rng = np.random.default_rng(1)
    for scale in (1e-3, 1.0, 1e4):
        costs = rng.uniform(0, 100, 7) * scale
        weights = rng.dirichlet(np.ones(7))
        tau = 0.01 * np.mean(costs)
        agg = Aggregator("cvar", weights, alpha=alpha, tau=tau)

        def over_t(t, weights=weights, tau=tau, costs=costs):
            return t + weights @ (tau * np.logaddexp(0.0, (costs - t) / tau)) / alpha

        ref = minimize_scalar(over_t, bounds=(costs.min() - 40 * tau, costs.max() + 40 * tau),
                              method="bounded", options={"xatol": 1e-12 * scale})
        value, grad = agg(costs, np.eye(7))  # grads = identity: grad is d value / d J
        assert value == pytest.approx(ref.fun, rel=1e-9)
        assert value <= ref.fun + 1e-12 * scale
        # d value / d J_s is the tail weight of scenario s: non-negative, summing to one
        assert np.all(grad >= 0) and grad.sum() == pytest.approx(1.0, rel=1e-9)


def test_scales_split_each_scenario_cost_into_its_cost_and_its_constraint_penalty():
    """``scales = (a, b)``: ``a`` times the cost without the soft constraints plus ``b``
    times the penalties, with the matching exact gradient."""
    x0, u, thetas, p = problem(0)
    w = weights("energy")
    w[kernels.W_LIM], w[kernels.W_QLIM] = 30.0, 0.5  # the angle penalty active too
    s = len(thetas)
    free = w.copy()
    free[kernels.W_TRACK] = free[kernels.W_LIM] = 0.0
    cost_only = kernels.plan_costs(x0, u, thetas, free, p, NO_GRAD, np.ones((s, 2)))
    total = kernels.plan_costs(x0, u, thetas, w, p, NO_GRAD, np.ones((s, 2)))
    penalty = kernels.plan_costs(x0, u, thetas, w, p, NO_GRAD, np.column_stack([np.zeros(s), np.ones(s)]))
    assert np.all(penalty > 0.0)
    np.testing.assert_allclose(penalty, total - cost_only, rtol=1e-9)
    scales = np.random.default_rng(3).uniform(0.0, 2.0, (s, 2))
    got = kernels.plan_costs(x0, u, thetas, w, p, NO_GRAD, scales)
    np.testing.assert_allclose(got, scales[:, 0] * cost_only + scales[:, 1] * penalty, rtol=1e-9)
    grad = np.empty((s, len(u)))
    kernels.plan_costs(x0, u, thetas, w, p, grad, scales)
    h = 1e-6
    fd = np.array([(kernels.plan_costs(x0, u + h * e, thetas, w, p, NO_GRAD, scales)
                    - kernels.plan_costs(x0, u - h * e, thetas, w, p, NO_GRAD, scales)) / (2 * h)
                   for e in np.eye(len(u))]).T
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
