"""The grid posterior and its time-uniform ambiguity set against their definitions.

Brute force here is NumPy's ``model.step`` on zooming grids (no numba, no adaptive box):
``Z_j = mean over Theta of L_j`` and ``A_k = {theta : L_j(theta) >= (1 - l) Z_j for all j <= k}``.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import riskmpc.envs  # noqa: F401  (registers the environment)
from riskmpc.agents.estimation import GridPosterior, ParticleFilter
from riskmpc.envs.model import CartPoleModel

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

MODEL = CartPoleModel()
CORNERS = [(0.05, 0.25), (0.05, 1.0), (0.5, 0.25), (0.5, 1.0)]


def record(params, steps: int, seed: int, amplitude: float = 5.0, x0=None, model=MODEL):
    """Transitions ``[(x, u, x_next)]`` of the env (prior box of ``model``) under uniform
    random forces, from ``x0`` (None: hanging at rest)."""
    env = gym.make("riskmpc/HiddenCartPole-v0", mass_bounds=model.mass_bounds,
                   length_bounds=model.length_bounds)
    x, _ = env.reset(seed=seed, options={"params": params, "initial_state": x0})
    out = []
    for u in np.random.default_rng([seed, 1]).uniform(-amplitude, amplitude, steps):
        y, *_ = env.step(np.array([u]))
        out.append((x, float(np.float32(u)), y))
        x = y
    return out


def log_lik(transitions, theta):
    """``log L(theta)`` (without the constant) by NumPy's dynamics, ``theta (P, 2)``."""
    out = np.zeros(len(theta))
    for x, u, y in transitions:
        out -= 0.5 * np.sum((y - MODEL.step(x, u, theta)) ** 2, axis=-1) / MODEL.noise_std ** 2
    return out


def brute_log_z(transitions, points: int = 150, rounds: int = 4) -> float:
    """``log mean_Theta L`` on a grid zooming onto the bulk of ``L`` (trapezoid rule)."""
    low, high = MODEL.prior_low, MODEL.prior_high
    volume = float(np.prod(high - low))
    for _ in range(rounds):
        axes = [np.linspace(low[d], high[d], points) for d in range(2)]
        theta = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 2)
        ll = log_lik(transitions, theta)
        trap = np.ones(points)
        trap[[0, -1]] = 0.5
        w = np.outer(trap, trap).ravel() * np.prod((high - low) / (points - 1))
        top = ll.max()
        log_z = top + math.log(np.sum(w * np.exp(ll - top))) - math.log(volume)
        live = theta[ll > top - 40.0]
        pad = (high - low) / (points - 1)
        low = np.maximum(MODEL.prior_low, live.min(axis=0) - pad)
        high = np.minimum(MODEL.prior_high, live.max(axis=0) + pad)
    return log_z


@pytest.mark.parametrize("params", [(0.2, 0.5), (0.05, 0.25)])
def test_set_equals_a_brute_force_evaluation_of_its_definition(params):
    steps = record(params, 10, seed=3)
    level = 0.9
    grid = GridPosterior(MODEL, coverage=level)
    brute_z = []
    for k, step in enumerate(steps, start=1):
        grid.update(*step)
        brute_z.append(brute_log_z(steps[:k]))
        # Z_k: the grid's (the smaller of two trapezoid rules) is at most 1 % above brute
        # force (over-estimates shrink the set) and at most 5 % below it
        assert brute_z[-1] - 0.05 <= grid.log_marginal <= brute_z[-1] + 0.01
    # points in and around A_k's box
    box = grid.ambiguity_box()
    pad = 0.5 * (box.high - box.low)
    theta = np.clip(np.random.default_rng(0).uniform(box.low - pad, box.high + pad, (3000, 2)),
                    MODEL.prior_low, MODEL.prior_high)
    slack = np.full(len(theta), np.inf)
    for k in range(1, len(steps) + 1):
        slack = np.minimum(slack, log_lik(steps[:k], theta) - brute_z[k - 1])
    assert np.all(grid.slack(theta) >= slack - 0.01) and np.all(grid.slack(theta) <= slack + 0.05)
    clear = np.abs(slack - math.log(1 - level)) > 0.05
    assert 50 < np.count_nonzero(grid.contains(theta)) < len(theta) - 50  # both kinds tested
    np.testing.assert_array_equal(grid.contains(theta)[clear], (slack >= math.log(1 - level))[clear])
    # the planning box holds every point of A_k
    assert np.all(grid.ambiguity_box().contains(theta[grid.contains(theta)]))


@pytest.mark.parametrize("params", CORNERS)
def test_a_corner_theta_stays_in_nested_sets_that_reach_the_corner(params):
    grid = GridPosterior(MODEL, coverage=0.99)
    box = grid.ambiguity_box()
    assert np.array_equal(box.low, MODEL.prior_low) and np.array_equal(box.high, MODEL.prior_high)
    for step in record(params, 60, seed=11):
        grid.update(*step)
        new = grid.ambiguity_box()
        assert new.is_subset_of(box)  # nested at every step
        assert grid.contains(np.array(params)) and new.contains(np.array(params))
        box = new
    assert box.radius < 0.03  # it shrank onto the corner (prior radius 0.45)
    near = [np.isclose(box.low[d], MODEL.prior_low[d]) if params[d] == MODEL.prior_low[d]
            else np.isclose(box.high[d], MODEL.prior_high[d]) for d in range(2)]
    assert all(near)  # the box touches the corner's two edges


@pytest.mark.slow
def test_grid_posterior_matches_the_exact_posterior_and_a_calibrated_filter():
    steps = record((0.3, 0.7), 60, seed=5)
    grid = GridPosterior(MODEL, n_nodes=129, bulk=30.0)
    pf = ParticleFilter(MODEL, 4000, rng=np.random.default_rng(1), ess_threshold=0.5)
    for step in steps:
        grid.update(*step)
        pf.update(*step)
    # the exact posterior's moments on a fine grid over the grid's own box
    axes = [np.linspace(grid.box_low[d], grid.box_high[d], 300) for d in range(2)]
    theta = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 2)
    w = np.exp(log_lik(steps, theta) - log_lik(steps, theta).max())
    mean = w @ theta / w.sum()
    std = np.sqrt(w @ (theta - mean) ** 2 / w.sum())
    np.testing.assert_allclose(grid.mean(), mean, atol=0.02 * std.min())
    np.testing.assert_allclose(np.sqrt(np.diag(grid.covariance())), std, rtol=0.02)
    assert abs(grid.mass(*pf.credible_region(0.9).bounding_box()) - 0.9) < 0.05
    assert grid.mass(MODEL.prior_low, MODEL.prior_high) == pytest.approx(1.0)


def test_before_any_data_the_set_is_the_prior_and_never_leaves_it():
    grid = GridPosterior(MODEL)
    assert grid.contains(np.array(CORNERS)).all()
    assert not grid.contains(np.array([[0.6, 0.5], [0.2, 0.1]])).any()
    for step in record((0.2, 0.5), 5, seed=0):
        grid.update(*step)
    assert not grid.contains(np.array([[0.6, 0.5], [0.2, 0.1]])).any()
    grid.reset()
    assert grid.n_updates == 0 and grid.ambiguity_box().radius == pytest.approx(
        0.5 * np.hypot(*(MODEL.prior_high - MODEL.prior_low)))


@pytest.mark.parametrize("kwargs, match", [
    ({"coverage": 1.0}, "coverage"), ({"n_nodes": 32}, "odd"), ({"n_nodes": 7}, "odd"),
    ({"bulk": 0.0}, "bulk"), ({"max_regrids": -1}, "max_regrids")])
def test_bad_settings_raise_value_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GridPosterior(MODEL, **kwargs)


def test_bad_transition_raises_and_leaves_the_grid_untouched():
    grid = GridPosterior(MODEL)
    with pytest.raises(ValueError, match="finite"):
        grid.update([0.0, 0.0, np.nan, 0.0], 1.0, [0.0] * 4)
    assert grid.n_updates == 0


@pytest.mark.slow
def test_time_uniform_coverage_under_random_forcing():
    """theta* from the prior, 100 episodes of 100 steps: theta* in A_k for every k in at
    least l - 0.04 of them (Ville: >= l)."""
    level, episodes = 0.9, 100
    rng = np.random.default_rng(2026)
    kept = 0
    for e, theta in enumerate(MODEL.sample_prior(rng, episodes)):
        grid = GridPosterior(MODEL, coverage=level)
        ok = True
        for step in record(tuple(theta), 100, seed=100 + e, amplitude=10.0):
            grid.update(*step)
            ok &= bool(grid.contains(theta))
        kept += ok
    assert kept / episodes >= level - 0.04


@pytest.mark.slow
def test_filter_with_ess_resampling_is_calibrated_against_the_grid_posterior():
    """20 random-forcing trajectories, theta* from the prior: the filter's level-0.9 ETI box
    holds 0.88-0.92 of the exact posterior mass on average, >= 0.85 in 90 % of pairs."""
    rng = np.random.default_rng(7)
    masses = []
    for t, theta in enumerate(MODEL.sample_prior(rng, 20)):
        grid = GridPosterior(MODEL, n_nodes=129, bulk=30.0)
        pf = ParticleFilter(MODEL, 1000, rng=np.random.default_rng(t), ess_threshold=0.5)
        for k, step in enumerate(record(tuple(theta), 100, seed=500 + t), start=1):
            grid.update(*step)
            pf.update(*step)
            if k in (10, 50, 100):
                masses.append(grid.mass(*pf.credible_region(0.9).bounding_box()))
    masses = np.array(masses)
    assert 0.88 <= masses.mean() <= 0.92
    assert np.mean(masses >= 0.85) >= 0.9


WIDE = CartPoleModel(mass_bounds=(0.05, 2.0), length_bounds=(0.1, 2.0))


@pytest.mark.parametrize("params,x0,amplitude", [
    ((0.103, 0.126), (0.0, 0.0, 0.0, 0.0), 10.0),    # short light pole, wide prior
    ((0.05, 0.1), (0.0, 0.0, 0.0, 0.0), 2.0),        # the prior's lightest, shortest corner
    ((1.9, 1.9), (0.0, 0.0, 0.0, 0.0), 10.0),
    ((0.3, 0.2), (0.0, 0.0, math.pi - 0.05, 0.0), 1.0),  # near upright, weakly exciting
    ((0.8, 0.15), (0.0, 0.0, 0.0, 0.0), 0.5),
])
def test_the_planning_box_covers_every_point_of_the_exact_set(params, x0, amplitude):
    """Over a widened prior (m in [0.05, 2] kg, l in [0.1, 2] m), the planner's box holds
    every point that the exact set (``contains``, by replay) holds, at every step: on a
    dense sample of the prior, around the box and along each axis through theta*."""
    grid = GridPosterior(WIDE, coverage=0.9)
    rng = np.random.default_rng(11)
    low, high = WIDE.prior_low, WIDE.prior_high
    for k, step in enumerate(record(params, 12, 5, amplitude, x0, WIDE)):
        grid.update(*step)
        box = grid.ambiguity_box()
        span = np.maximum(box.high - box.low, 1e-3 * (high - low))
        near = rng.uniform(box.low - 3 * span, box.high + 3 * span, (3000, 2))
        lines = [np.column_stack([np.full(400, params[0]), np.linspace(low[1], high[1], 400)]),
                 np.column_stack([np.linspace(low[0], high[0], 400), np.full(400, params[1])])]
        points = np.vstack([rng.uniform(low, high, (3000, 2)), near, *lines, [params]])
        points = np.clip(points, low, high)
        held = points[grid.contains(points)]
        assert np.all(box.contains(held)), (
            f"step {k + 1}: {int(np.sum(~box.contains(held)))} points of the set outside {box}")
