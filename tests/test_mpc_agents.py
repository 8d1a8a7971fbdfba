"""The six MPC agents: registration, config validation, isolation from the hidden
parameters, bounded finite actions with the fallback, diagnostics and swing-up."""

from __future__ import annotations

import itertools
import math

import gymnasium as gym
import numpy as np
import pytest

import riskmpc.envs  # noqa: F401  (registers the environment)
from riskmpc.agents import ConfigError, agent_traits, config_keys, load_agent_class, make_agent
from riskmpc.envs.cartpole import HiddenCartPoleEnv
from riskmpc.envs.model import CartPoleModel, CartPoleParams

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

LEARNERS = ("nominal", "tube", "stochastic", "risk-averse", "cvar")
ALL = LEARNERS + ("oracle",)
MODEL = CartPoleModel()
FAST = {"n_particles": 200, "max_iterations": 5, "n_scenarios": 4}
CLASSES = {name: load_agent_class(name) for name in ALL}  # the registry scan, once


def build(name, **config):
    """Agent ``name`` with the FAST settings it uses, then ``config``."""
    cls = CLASSES[name]
    fast = {k: v for k, v in FAST.items() if k in config_keys(cls)}
    extra = {"params": (0.2, 0.5)} if name == "oracle" else {}
    return cls(MODEL, **{**fast, **config, **extra})


def run(agent, theta=(0.2, 0.5), steps=100, seed=0):
    env = gym.make("riskmpc/HiddenCartPole-v0")
    obs, _ = env.reset(seed=seed, options={"params": theta})
    agent.reset(obs, seed=seed)
    qs, actions, diags = [], [], []
    for _ in range(steps):
        action = agent.act(obs)
        actions.append(action)
        diags.append(agent.diagnostics())
        obs, *_ = env.step(action)
        qs.append(obs[2])
    return np.array(qs), np.array(actions), diags


@pytest.mark.parametrize("config", [{"horizon": 0}, {"horizon": 2.5}, {"credible_level": 1.0},
                                    {"credible_level": 0.0}, {"policy": "greedy"}, {"alpha": 0.0},
                                    {"terminal_cost": "quartic"}, {"region": "box"},
                                    {"n_scenarios": 0}, {"time_budget": -1.0},
                                    {"n_particles": 1}, {"energy_weight": -1.0},
                                    {"catch_iterations": 0}, {"restarts": "yes"},
                                    {"no_such_key": 1}])
@pytest.mark.parametrize("name", ALL)
def test_bad_config_raises_before_any_episode(name, config):
    with pytest.raises(ConfigError) as info:
        build(name, **config)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("name, unused", [
    ("oracle", {"n_particles": 100}), ("oracle", {"resample_ess": 1.0}),
    ("oracle", {"credible_level": 0.9}), ("oracle", {"region": "eti"}),
    ("oracle", {"n_scenarios": 9}), ("risk-averse", {"alpha": 0.2}), ("nominal", {"n_scenarios": 9}),
    ("nominal", {"alpha": 0.2}), ("stochastic", {"smoothing": 0.1}), ("tube", {"alpha": 0.2}),
    ("tube", {"misspecification": "off"}), ("nominal", {"coverage": 0.9}),
    ("risk-averse", {"level": 0.9})])
def test_keys_an_agent_does_not_use_are_refused_with_the_allowed_ones(name, unused):
    """Each agent's ``Config`` holds exactly the keys it reads: any other is refused,
    naming the allowed ones (``level`` is two keys now: credible_level and coverage)."""
    with pytest.raises(ConfigError, match=rf"unknown config key\(s\) \['{next(iter(unused))}'\].*"
                                          r"allowed: \[.*'horizon'"):
        build(name, **unused)


def test_keys_an_agent_uses_are_accepted():
    assert build("cvar", alpha=0.3).config.alpha == 0.3
    assert build("nominal", credible_level=0.8, region="hpd").config.credible_level == 0.8
    assert build("risk-averse", coverage=0.95).config.coverage == 0.95
    assert build("risk-averse", n_scenarios=9, smoothing=0.1).config.n_scenarios == 9
    assert build("oracle", horizon=5).config.horizon == 5


def test_oracle_requires_its_parameters():
    with pytest.raises(ValueError, match="params"):
        make_agent("oracle", MODEL)
    assert agent_traits(make_agent("oracle", MODEL, params=(0.3, 0.6))).requires_true_params
    assert not any(agent_traits(CLASSES[n]).requires_true_params for n in LEARNERS)


def _reachable(obj, depth=0, seen=None):
    seen = set() if seen is None else seen
    if id(obj) in seen or depth > 6:
        return
    seen.add(id(obj))
    yield obj
    children = []
    if isinstance(obj, dict):
        children = list(obj.values())
    elif isinstance(obj, (list, tuple, set)):
        children = list(obj)
    elif hasattr(obj, "__dict__"):
        children = list(vars(obj).values())
    for child in children:
        if not isinstance(child, (np.ndarray, str, bytes, int, float)):
            yield from _reachable(child, depth + 1, seen)


@pytest.mark.parametrize("name", LEARNERS)
def test_learning_agents_cannot_reach_the_hidden_parameters(name):
    agent = build(name)
    run(agent, theta=(0.37, 0.81), steps=3)
    for obj in _reachable(agent):
        assert not isinstance(obj, (HiddenCartPoleEnv, CartPoleParams, gym.Env))
    # and the estimate is from the data, not the truth
    assert not np.allclose(agent.diagnostics()["estimate"], (0.37, 0.81), atol=1e-9)


@pytest.mark.parametrize("name", ALL)
def test_actions_are_finite_bounded_and_diagnostics_complete(name):
    agent = build(name)
    qs, actions, diags = run(agent, steps=8)
    assert actions.shape == (8, 1) and np.all(np.isfinite(actions))
    assert np.all(np.abs(actions) <= MODEL.force_bound)
    d = diags[-1]
    for key in ("solve_time", "iterations", "solver_failures", "plan_value", "warm_value"):
        assert key in d
    assert all(x["plan_value"] <= x["warm_value"] for x in diags)
    if name != "oracle":
        low, high = d["estimate_low"], d["estimate_high"]
        assert low.shape == high.shape == d["estimate"].shape == (2,)
        assert np.all(low <= high) and d["radius"] >= 0
        # the reported region is the filter's level-0.9 ETI box: each axis holds 90% of the
        # posterior weight, so the box holds >= 80% (union bound), and nothing off the prior
        region, level = d["credible_region"], agent.config.credible_level
        cloud = agent.estimator.filter
        inside = np.asarray(region.contains(cloud.particles), dtype=float)
        assert cloud.weights @ inside >= 2 * level - 1 - 1e-9
        assert not bool(region.contains(2 * MODEL.prior_high))
        assert 0 < d["ess"] <= FAST["n_particles"]


def test_radius_of_the_risk_averse_ambiguity_set_never_grows():
    _, _, diags = run(build("risk-averse"), steps=30)
    radii = np.array([d["radius"] for d in diags])
    assert np.all(np.diff(radii) <= 1e-12) and radii[-1] < radii[0]


def test_tube_plans_over_the_fixed_prior_box():
    _, _, diags = run(build("tube"), steps=5)
    box_radius = 0.5 * np.hypot(*(MODEL.prior_high - MODEL.prior_low))
    assert all(d["radius"] == pytest.approx(box_radius) for d in diags)


@pytest.mark.parametrize("name", ["risk-averse", "oracle"])
def test_failed_solves_fall_back_and_are_counted(name):
    agent = build(name) if name != "oracle" else build(name, select_energy_weights=())
    for solver in (agent._far, agent._near):
        solver.weights[0] = math.nan
    _, actions, diags = run(agent, steps=4)
    assert np.all(np.isfinite(actions)) and np.all(np.abs(actions) <= MODEL.force_bound)
    assert diags[-1]["solver_failures"] == 4


@pytest.mark.parametrize("theta", [(0.05, 0.25), (0.5, 0.25)])
def test_risk_averse_keeps_a_corner_theta_and_swings_up(theta):
    """The time-uniform set starts at the prior box, holds a corner theta* at every step
    and shrinks onto it (eq. 14 on particle regions froze at the whole prior here)."""
    agent = CLASSES["risk-averse"](MODEL)  # the default settings
    qs, _, diags = run(agent, theta=theta)
    boxes = [d["ambiguity_set"] for d in diags]
    assert all(b.contains(np.array(theta)) for b in boxes)
    assert all(b.is_subset_of(a) for a, b in itertools.pairwise(boxes))
    assert boxes[-1].radius < 0.05 * boxes[0].radius
    assert np.all(np.abs(qs[-20:] - math.pi) < 0.2)


def _closed_loop_cost(agent, x0, steps, theta):
    """Total stage cost of ``agent`` over ``steps`` noise-free steps from ``x0``."""
    agent.reset(np.array(x0), seed=1)
    x, total = tuple(x0), 0.0
    for _ in range(steps):
        u = float(agent.act(np.array(x))[0])
        total += MODEL.stage_cost_scalar(x, u)
        x = MODEL.step_scalar(x, u, *theta)
    return total


def test_oracle_runs_the_candidate_of_lowest_simulated_cost():
    from riskmpc.agents.mpc.variants import simulated_cost

    agent = CLASSES["oracle"](MODEL, params=(0.05, 0.25))
    x0 = (0.0, 0.0, 0.0, 0.0)
    weights = (5000.0, 2000.0, 20000.0)
    costs = {w: _closed_loop_cost(agent._candidate(w), x0, 100, (0.05, 0.25)) for w in weights}
    # the kept simulation is the closed loop itself, whatever seed the episode has
    assert costs == {w: simulated_cost(MODEL, agent._candidate(w).config, x0) for w in weights}
    hits = simulated_cost.cache_info().hits
    agent.reset(np.zeros(4), seed=0)  # simulates nothing: the three costs are kept
    assert simulated_cost.cache_info().hits == hits + 3
    assert agent.diagnostics()["selected_energy_weight"] == min(costs, key=costs.get)
    assert len(set(costs.values())) == 3  # the candidates really differ
    plain = CLASSES["oracle"](MODEL, params=(0.05, 0.25), select_energy_weights=[])
    plain.reset(x0, seed=0)
    assert plain.diagnostics()["selected_energy_weight"] == 5000.0
    with pytest.raises(ValueError, match="select_energy_weights"):
        CLASSES["oracle"](MODEL, params=(0.2, 0.5), select_energy_weights=[-1.0])


def test_oracle_swings_up_and_holds():
    qs, _, diags = run(CLASSES["oracle"](MODEL, params=(0.2, 0.5)))
    assert np.all(np.abs(qs[-20:] - math.pi) < 0.2)
    assert diags[-1]["solver_failures"] == 0


@pytest.mark.parametrize("name", ["risk-averse", "nominal", "stochastic"])
@pytest.mark.parametrize("theta", [(0.2, 0.5), (0.45, 0.9), (0.08, 0.3)])
def test_learning_agents_swing_up_at_default_settings(name, theta):
    qs, _, _ = run(CLASSES[name](MODEL), theta=theta, seed=1)
    assert np.all(np.abs(qs[-20:] - math.pi) < 0.2)


@pytest.mark.parametrize("x0", [(0.25, 1.0, 0.0, 0.0), (0.3, 0.6, 0.0, -3.0)])
@pytest.mark.parametrize("config", [{}, {"track_backoff": 0.1}, {"constraint_scenarios": 4}],
                         ids=str)
def test_each_constraint_option_keeps_every_scenario_on_the_track(x0, config):
    """A cart near the end of a 0.4 m track, moving out, before any data (A_0 = the prior
    box): nominal's plan keeps its one scenario on the track but drives the cart off it
    for other points of A_0; every constraint option of risk-averse keeps all 25 points of
    A_0's 5 x 5 grid on the track. (The paper's hedge, the worst case of cost and penalty
    over the box's corners and centre, lets one of them reach 0.408 m from the second
    state.)"""
    from riskmpc.agents.estimation import BoxRegion
    from riskmpc.agents.mpc import kernels

    model = CartPoleModel(track_limit=0.4)
    points = BoxRegion(model.prior_low, model.prior_high).scenarios(25)
    weights = np.zeros(kernels.N_WEIGHTS)
    weights[[kernels.W_CART, kernels.W_GRAV, kernels.W_DT]] = model.cart_mass, model.gravity, model.dt
    x0 = np.array(x0)

    def furthest(agent) -> float:
        agent.reset(x0, seed=0)
        agent.act(x0)
        return float(kernels.max_cart_positions(x0, agent.diagnostics()["plan"], points, weights).max())

    assert furthest(make_agent("nominal", model)) > 0.45
    assert furthest(make_agent("risk-averse", model, **config)) <= 0.4
