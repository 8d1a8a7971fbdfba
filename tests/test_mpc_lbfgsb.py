"""The direct L-BFGS-B driver is SciPy's ``minimize(method="L-BFGS-B")``, bit for bit."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from scipy.optimize import Bounds, minimize

import riskmpc.envs  # noqa: F401  (registers the environment)
from riskmpc.agents.mpc import lbfgsb, solver
from riskmpc.agents.mpc.aggregation import Aggregator
from riskmpc.agents.mpc.lbfgsb import minimize_lbfgsb
from riskmpc.agents.mpc.solver import PlanningCost, PlanSolver
from riskmpc.agents.registry import make_agent
from riskmpc.envs.model import CartPoleModel

MODEL = CartPoleModel()


def planner_problem(seed, kind="max"):
    """The objective of one planning step: random state, scenarios and smooth max / CVaR."""
    rng = np.random.default_rng(seed)
    plan = PlanSolver(MODEL, 8, PlanningCost("energy", 20.0), "optimal", 200, None)
    x0 = rng.normal(size=4) * [0.5, 1.0, 2.0, 2.0]
    thetas = MODEL.sample_prior(rng, 5)
    p = np.zeros((5, 4, 4))
    agg = Aggregator(kind, np.full(5, 0.2), smoothing=0.01).calibrated(
        plan.scenario_costs(x0, np.zeros(8), thetas, p))
    grads = np.empty((5, 8))

    def fun(z):
        from riskmpc.agents.mpc import kernels
        costs = kernels.plan_costs(x0, z, thetas, plan.weights, p, grads, np.ones((len(thetas), 2)))
        return agg(costs, grads)

    low = np.full(8, -10.0)
    z0 = rng.uniform(-12, 12, 8)  # partly out of bounds
    return fun, z0, low, -low


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("tolerance", [solver.OPTIMAL_TOLERANCE, solver.SUBOPTIMAL_TOLERANCE])
def test_direct_driver_equals_scipy_minimize(seed, tolerance):
    # with a SciPy whose routine is not the known one (lbfgsb.DIRECT False) the driver is
    # minimize itself, and this still checks the iteration count and the callback
    fun, z0, low, high = planner_problem(seed, kind=("max", "cvar")[seed % 2])
    for maxiter in (3, 200):
        steps = []
        x, nit, nfev = minimize_lbfgsb(fun, z0, low, high, maxiter=maxiter, maxfun=810,
                                       callback=lambda: steps.append(1), **tolerance)
        ref = minimize(fun, z0, jac=True, method="L-BFGS-B", bounds=Bounds(low, high),
                       options={"maxiter": maxiter, "maxfun": 810, **tolerance})
        assert np.array_equal(x, ref.x) and nit == ref.nit == len(steps) and nfev == ref.nfev


def test_fallback_through_minimize_gives_the_same_closed_loop(monkeypatch):
    def episode():
        env = gym.make("riskmpc/HiddenCartPole-v0", max_episode_steps=15)
        agent = make_agent("risk-averse", env.unwrapped.model, horizon=5, terminal_cost="stage",
                           policy="optimal", max_iterations=200, restarts=False)
        obs, _ = env.reset(seed=3, options={"params": (0.2, 0.5)})
        agent.reset(obs, seed=3)
        actions, done = [], False
        while not done:
            actions.append(agent.act(obs))
            obs, _, terminated, truncated, _ = env.step(actions[-1])
            done = terminated or truncated
        return np.array(actions)

    direct = episode()
    monkeypatch.setattr(lbfgsb, "DIRECT", False)
    assert np.array_equal(direct, episode())


def test_objective_errors_propagate_from_both_paths(monkeypatch):
    def fun(z):
        raise ZeroDivisionError("boom")

    for direct in (True, False):
        monkeypatch.setattr(lbfgsb, "DIRECT", direct and lbfgsb.DIRECT)
        with pytest.raises(ZeroDivisionError):
            minimize_lbfgsb(fun, np.zeros(3), np.full(3, -1.0), np.ones(3), maxiter=5,
                            maxfun=30, ftol=1e-12, gtol=1e-8)
