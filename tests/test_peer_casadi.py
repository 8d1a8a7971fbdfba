"""The CasADi/IPOPT peer solves the risk-averse agent's problem exactly as our kernel states it."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("casadi")

from riskmpc.agents import make_agent  # noqa: E402
from riskmpc.agents.base import ConfigError  # noqa: E402
from riskmpc.agents.mpc import Aggregator, PlanningCost, PlanSolver, kernels, lqr_table  # noqa: E402
from riskmpc.agents.mpc.peer_casadi import HESSIANS, IpoptPlanSolver, build_epigraph_nlp, pack_parameters  # noqa: E402
from riskmpc.envs.model import CartPoleModel  # noqa: E402

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

MODEL = CartPoleModel()
COSTS = {
    "energy+limit": PlanningCost("energy", 3000.0, cart_weight=300.0, angle_margin=0.4,
                                 limit_weight=50.0),
    "lqr+backoff": PlanningCost("lqr", angle_backoff=0.1, angle_margin=0.2, limit_weight=5.0),
    "stage": PlanningCost("stage"),
}


def _terminal_p(cost: PlanningCost, thetas: np.ndarray) -> np.ndarray:
    if cost.terminal == "lqr":
        return lqr_table(MODEL).lookup(thetas)[0]
    return np.zeros((len(thetas), 4, 4))


@pytest.mark.parametrize("horizon, n_scenarios", [(1, 1), (4, 3), (10, 5)])
@pytest.mark.parametrize("cost_name", sorted(COSTS))
def test_scenario_costs_equal_the_kernel(horizon: int, n_scenarios: int, cost_name: str) -> None:
    cost = COSTS[cost_name]
    weights = cost.weights(MODEL)
    nlp = build_epigraph_nlp(horizon, n_scenarios)
    rng = np.random.default_rng(horizon * 100 + n_scenarios)
    for _ in range(5):
        # states on both sides of the soft angle limit, plans inside the force bound
        x0 = rng.normal(size=4) * [0.5, 1.0, 3.0, 4.0]
        plan = rng.uniform(-MODEL.force_bound, MODEL.force_bound, horizon)
        thetas = MODEL.sample_prior(rng, n_scenarios)
        p = _terminal_p(cost, thetas)
        expected = kernels.plan_costs(x0, plan, thetas, weights, p, np.zeros((0, 0)),
                                      np.ones((len(thetas), 2)))
        got = np.asarray(nlp.costs(plan, pack_parameters(x0, thetas, weights, p))).ravel()
        np.testing.assert_allclose(got, expected, rtol=1e-9, atol=0)


# (planning cost, x0): swing-up from rest, mid-swing, catch near upright (LQR terminal)
PROBLEMS = [("energy+limit", (0.0, 0.0, 0.0, 0.0)), ("energy+limit", (0.3, 0.5, 1.5, 2.0)),
            ("lqr+backoff", (0.1, 0.0, math.pi - 0.3, 0.5)), ("stage", (0.0, 0.0, math.pi - 0.5, 0.0))]


@pytest.mark.parametrize("hessian", HESSIANS)
@pytest.mark.parametrize("cost_name, x0", PROBLEMS)
def test_ipopt_optimum_no_worse_than_lbfgsb(cost_name: str, x0: tuple, hessian: str) -> None:
    horizon, n_scenarios = 10, 5
    cost, x0 = COSTS[cost_name], np.array(x0)
    thetas = MODEL.sample_prior(np.random.default_rng(7), n_scenarios)
    p = _terminal_p(cost, thetas)
    aggregator = Aggregator("max", np.full(n_scenarios, 1.0 / n_scenarios), smoothing=0.01)
    warm = np.zeros(horizon)
    ours = PlanSolver(MODEL, horizon, cost, "optimal", 50, None).solve(x0, thetas, aggregator, warm, p)
    peer_solver = IpoptPlanSolver(MODEL, horizon, cost, hessian=hessian)
    peer = peer_solver.solve(x0, thetas, aggregator, warm, p)
    ours_max = peer_solver.worst_case(x0, ours.plan, thetas, p)
    assert not peer.failed
    assert peer.value == pytest.approx(peer_solver.worst_case(x0, peer.plan, thetas, p), rel=1e-12)
    assert peer.value < peer.warm_value
    assert np.all(np.abs(peer.plan) <= MODEL.force_bound)
    # IPOPT minimises the exact max; ours its smooth upper bound: IPOPT's max is the lower
    assert peer.value <= ours_max * (1 + 1e-6)
    # ... but not by much: both reach the same optimum up to the smoothing's effect
    assert peer.value >= 0.9 * ours_max


def test_never_worse_than_the_best_start() -> None:
    """Paper eq. 20 for the peer: with one IPOPT iteration the plan is still no worse than
    the best of the warm start and the restarts."""
    cost, x0 = COSTS["energy+limit"], np.zeros(4)
    thetas = MODEL.sample_prior(np.random.default_rng(3), 3)
    p = _terminal_p(cost, thetas)
    solver = IpoptPlanSolver(MODEL, 6, cost, max_iter=1)
    guesses = (np.full(6, MODEL.force_bound), np.full(6, -MODEL.force_bound))
    result = solver.solve(x0, thetas, Aggregator("max", np.full(3, 1 / 3)), np.zeros(6), p, guesses)
    starts = [solver.worst_case(x0, g, thetas, p) for g in (np.zeros(6), *guesses)]
    assert result.value <= min(starts)
    assert result.warm_value == starts[0]


def test_only_worst_case_aggregators() -> None:
    solver = IpoptPlanSolver(MODEL, 3, COSTS["stage"])
    with pytest.raises(ValueError, match="max"):
        solver.solve(np.zeros(4), np.array([[0.2, 0.5]]), Aggregator("mean", np.ones(1)),
                     np.zeros(3), np.zeros((1, 4, 4)))


def test_agent_config_is_validated() -> None:
    with pytest.raises(ConfigError):
        make_agent("risk-averse-ipopt", MODEL, ipopt_iterations=5)
    with pytest.raises(ValueError, match="ipopt_tol"):
        make_agent("risk-averse-ipopt", MODEL, ipopt_tol=0.0)
    with pytest.raises(ValueError, match="ipopt_hessian"):
        make_agent("risk-averse-ipopt", MODEL, ipopt_hessian="bfgs")


def _spy(agent) -> list:
    """Record the scenarios and warm start each solve of ``agent`` is given."""
    seen = []
    for solver in {id(s): s for s in (agent._far, agent._near)}.values():
        solve = solver.solve

        def spy(x0, thetas, aggregator, warm, terminal_p, guesses=(), *rest, _solve=solve):
            seen.append((thetas.copy(), warm.copy(), terminal_p.copy(), len(guesses)))
            return _solve(x0, thetas, aggregator, warm, terminal_p, guesses, *rest)

        solver.solve = spy
        if hasattr(solver, "step"):  # our PlanSolver plans in one compiled call
            step = solver.step

            def step_spy(x0, thetas, aggregator, warm, terminal_p, gains, n_warm, restarts,
                         *rest, _step=step):
                seen.append((thetas.copy(), warm.copy(), terminal_p.copy(), 2 if restarts else 0))
                return _step(x0, thetas, aggregator, warm, terminal_p, gains, n_warm, restarts,
                             *rest)

            solver.step = step_spy
    return seen


def test_peer_agent_plans_over_the_same_scenarios() -> None:
    """Fed the same observations and actions, the peer and the risk-averse agent build the
    same scenarios, terminal matrices and restarts at every step; only the plans differ
    (the peer solves the paper's hedge, so ours is given it too)."""
    import gymnasium as gym

    import riskmpc.envs  # noqa: F401

    config = dict(horizon=6, n_scenarios=4, n_particles=200)
    env = gym.make("riskmpc/HiddenCartPole-v0")
    obs, _ = env.reset(seed=5, options={"params": (0.2, 0.5),
                                        "initial_state": (0.0, 0.0, math.pi - 0.4, 0.0)})
    peer = make_agent("risk-averse-ipopt", env.unwrapped.model, **config)
    ours = make_agent("risk-averse", env.unwrapped.model, hedge="paper", **config)
    seen_peer, seen_ours = _spy(peer), _spy(ours)
    peer.reset(obs, seed=11)
    ours.reset(obs, seed=11)
    for _ in range(4):
        action = peer.act(obs)
        ours.act(obs)
        ours._previous = peer._previous  # replay the peer's last force in our filter
        obs, *_ = env.step(action)
    assert len(seen_peer) == len(seen_ours) == 4
    for (t_peer, _, p_peer, g_peer), (t_ours, _, p_ours, g_ours) in zip(seen_peer, seen_ours, strict=False):
        np.testing.assert_array_equal(t_peer, t_ours)
        np.testing.assert_array_equal(p_peer, p_ours)
        assert g_peer == g_ours
    assert peer.diagnostics()["radius"] == ours.diagnostics()["radius"]
    assert peer.diagnostics()["solver_failures"] == 0


@pytest.mark.parametrize("key, value", [("max_iterations", 10), ("policy", "optimal"),
                                        ("smoothing", 0.1)])
def test_lbfgsb_keys_are_refused(key, value) -> None:
    with pytest.raises(ConfigError, match=rf"unknown config key\(s\) \['{key}'\]"):
        make_agent("risk-averse-ipopt", MODEL, **{key: value})
