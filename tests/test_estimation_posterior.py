"""The particle filter against the exact posterior of recorded trajectories.

theta is static, so the exact posterior of a trajectory is the uniform prior times the
product of the Gaussian transition likelihoods; :func:`grid_posterior` evaluates it on a
grid that zooms three times onto the region within 30 log-units of its maximum (120 x 120
points per round), which resolves posteriors far narrower than the prior.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from scipy.stats import binom

import riskmpc.envs  # noqa: F401  (registers the environment)
from riskmpc.agents.estimation import AmbiguitySet, FisherInformation, ParticleFilter, credible_region
from riskmpc.envs.model import CartPoleModel

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

TRUTH = (0.2, 0.5)


def record(seed: int, params, steps: int, amplitude: float = 5.0, noise_std: float = 0.01):
    """An env trajectory under i.i.d. uniform forces in [-amplitude, amplitude] N.

    Returns ``(model, xs (steps + 1, 4), us (steps,))``.
    """
    env = gym.make("riskmpc/HiddenCartPole-v0", noise_std=noise_std)
    x, _ = env.reset(seed=seed, options={"params": params})
    forces = np.random.default_rng([seed, 1]).uniform(-amplitude, amplitude, steps)
    xs = [x]
    for u in forces:
        x, *_ = env.step(np.array([u]))
        xs.append(x)
    return env.unwrapped.model, np.array(xs), forces


def grid_posterior(model: CartPoleModel, xs, us, points: int = 120, rounds: int = 3):
    """Exact posterior on a zooming grid: ``(theta (G, 2), weights (G,))``."""
    low, high = model.prior_low, model.prior_high
    for _ in range(rounds):
        axes = [np.linspace(low[d], high[d], points) for d in range(2)]
        theta = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 2)
        loglik = np.zeros(len(theta))
        for k, u in enumerate(us):
            loglik -= 0.5 * np.sum((xs[k + 1] - model.step(xs[k], u, theta)) ** 2, axis=-1)
        loglik /= model.noise_std ** 2
        live = theta[loglik > loglik.max() - 30.0]
        pad = (high - low) / (points - 1)
        low = np.maximum(model.prior_low, live.min(axis=0) - pad)
        high = np.minimum(model.prior_high, live.max(axis=0) + pad)
    weights = np.exp(loglik - loglik.max())
    return theta, weights / weights.sum()


def run_filter(model, xs, us, seed: int, **kwargs) -> ParticleFilter:
    pf = ParticleFilter(model, rng=np.random.default_rng(seed), **kwargs)
    for k, u in enumerate(us):
        pf.update(xs[k], u, xs[k + 1])
    return pf


def moments(theta, weights):
    mean = weights @ theta
    return mean, np.sqrt(weights @ (theta - mean) ** 2)


@pytest.mark.parametrize("seed,params,steps,amplitude", [
    (0, TRUTH, 30, 5.0), (1, (0.4, 0.8), 60, 5.0), (2, (0.1, 0.3), 100, 5.0),
    (4, TRUTH, 20, 0.0)])  # u = 0: only the process noise excites the hanging pole
def test_filter_matches_grid_posterior(seed, params, steps, amplitude):
    model, xs, us = record(seed, params, steps, amplitude)
    theta, w = grid_posterior(model, xs, us)
    g_mean, g_std = moments(theta, w)
    pf = run_filter(model, xs, us, seed)
    p_std = np.sqrt(np.diag(pf.covariance()))
    # tolerance: the mean within one posterior std, the std within 35 %, and the ETI
    # bounds within one std (1000 particles; Monte Carlo error alone is ~0.1 std)
    assert np.all(np.abs(pf.mean() - g_mean) <= 1.0 * g_std)
    assert np.all((p_std > 0.65 * g_std) & (p_std < 1.35 * g_std))
    g_box = credible_region(theta, w, 0.9).bounding_box()
    p_box = pf.credible_region(0.9).bounding_box()
    for g, p in zip(g_box, p_box, strict=False):
        assert np.all(np.abs(g - p) <= 1.0 * g_std)


def test_consistency_under_exciting_input():
    """Theorem 1: the posterior concentrates on theta*. Over 5 episodes of 100 steps the
    level-0.9 region's radius falls below 5 % of the prior width (its diagonal) and the
    mean comes within 5 % of theta*. The ambiguity set A_k does not always follow: eq. (14)
    stalls once C_k sticks out of A_{k-1}, for good if A_{k-1} missed theta* (measured
    over 40 such episodes: eps_100 < 5 % in 31 with rule="paper", 39 with "intersect");
    here it must in at least 3 of the 5 episodes for each rule."""
    prior_width = float(np.hypot(*(CartPoleModel().prior_high - CartPoleModel().prior_low)))
    shrunk = {"paper": 0, "intersect": 0}
    for seed in range(5):
        model, xs, us = record(seed, TRUTH, 100)
        pf = ParticleFilter(model, rng=np.random.default_rng(seed))
        sets = {rule: AmbiguitySet(0.9, "eti", rule=rule) for rule in shrunk}
        for k, u in enumerate(us):
            pf.update(xs[k], u, xs[k + 1])
            for amb in sets.values():
                amb.update(pf.particles, pf.weights)
        assert pf.credible_region(0.9).radius < 0.05 * prior_width
        assert np.all(np.abs(pf.mean() - TRUTH) < 0.05 * np.array(TRUTH))
        for rule, amb in sets.items():
            shrunk[rule] += amb.radius < 0.05 * prior_width
    assert min(shrunk.values()) >= 3, shrunk


def test_hanging_pole_at_rest_is_a_blind_region():
    """u = 0 at x = 0: f(0, 0, theta) = 0 for every theta, so observing the pole stay at
    rest carries no information: the posterior stays the prior and so does the filter."""
    model = CartPoleModel()
    rest = np.zeros(4)
    pf = ParticleFilter(model, rng=np.random.default_rng(4))
    fi = FisherInformation(model)
    for _ in range(100):
        step = pf.update(rest, 0.0, rest)
        fi.update(rest, 0.0)
    assert step.ess == pytest.approx(model_n := pf.n_particles) and not step.degenerate
    width = model.prior_high - model.prior_low
    assert np.all(np.abs(pf.mean() - 0.5 * (model.prior_low + model.prior_high)) < 0.03 * width)
    std = np.sqrt(np.diag(pf.covariance()))
    assert np.all(np.abs(std / (width / np.sqrt(12.0)) - 1.0) < 0.05)
    assert pf.diagnostics()["survivors"] == model_n
    assert np.all(fi.matrix == 0.0) and np.all(np.isinf(fi.crlb_std))


def test_fisher_information_predicts_the_posterior_spread():
    """For many informative steps the posterior std along the eigenvectors of the
    accumulated information is its Cramer-Rao bound (asymptotic normality)."""
    model, xs, us = record(5, TRUTH, 60)
    fi = FisherInformation(model, theta=TRUTH)
    for k, u in enumerate(us):
        fi.update(xs[k], u)
    theta, w = grid_posterior(model, xs, us)
    mean = w @ theta
    cov = ((theta - mean) * w[:, None]).T @ (theta - mean)
    vecs = np.linalg.eigh(fi.matrix)[1]
    grid_std = np.sqrt(np.diag(vecs.T @ cov @ vecs))
    assert np.all(np.abs(grid_std / fi.crlb_std - 1.0) < 0.3)
    assert fi.eigenvalues[0] <= fi.eigenvalues[1]
    direction = fi.least_informed_direction
    assert np.isclose(np.linalg.norm(direction), 1.0)
    assert np.allclose(fi.matrix @ direction, fi.eigenvalues[0] * direction)


@pytest.mark.parametrize("rule", ["paper", "intersect"])
@pytest.mark.parametrize("kind", ["eti", "hpd"])
def test_ambiguity_set_shrinks_forward(kind, rule):
    """Eq. (14): every A_k lies inside A_{k-1} and eps_k never increases."""
    model, xs, us = record(6, TRUTH, 40)
    pf = ParticleFilter(model, rng=np.random.default_rng(6))
    amb = AmbiguitySet(0.9, kind, support=(model.prior_low, model.prior_high), rule=rule)
    previous, radii = None, []
    for k, u in enumerate(us):
        pf.update(xs[k], u, xs[k + 1])
        region = amb.update(pf.particles, pf.weights)
        if previous is not None:
            assert region.is_subset_of(previous)
            assert region is previous or amb.accepted
        previous = region
        radii.append(amb.radius)
        assert np.all(previous.contains(amb.scenarios()))
    assert np.all(np.diff(radii) <= 0.0)
    assert amb.n_accepted > 1
    if rule == "intersect":
        assert radii[-1] < 0.2 * radii[0]


@pytest.mark.slow
def test_credible_regions_are_calibrated():
    """Over 100 episodes with theta* drawn from the prior, the level-0.9 region holds
    theta* in a fraction inside the central 99.8 % interval of Binomial(100, 0.9),
    [80, 98]: for the exact grid posterior (validating the test) and for the filter."""
    episodes, steps, level = 100, 10, 0.9
    prior_rng = np.random.default_rng(2024)
    hits = {"grid": 0, "eti": 0, "hpd": 0}
    for episode in range(episodes):
        model = CartPoleModel()
        truth = tuple(model.sample_prior(prior_rng))
        model, xs, us = record(100 + episode, truth, steps)
        theta, w = grid_posterior(model, xs, us)
        hits["grid"] += bool(credible_region(theta, w, level).contains(truth))
        pf = run_filter(model, xs, us, episode)
        hits["eti"] += bool(pf.credible_region(level, "eti").contains(truth))
        hits["hpd"] += bool(pf.credible_region(level, "hpd").contains(truth))
    low, high = binom.ppf(0.001, episodes, level), binom.ppf(0.999, episodes, level)
    assert (low, high) == (80, 98)
    for kind, count in hits.items():
        assert low <= count <= high, (kind, hits)


def test_fisher_information_of_a_whole_trajectory_at_once_equals_step_by_step():
    model, xs, us = record(8, TRUTH, 30)
    one, batch = FisherInformation(model, theta=TRUTH), FisherInformation(model, theta=TRUTH)
    for k, u in enumerate(us):
        one.update(xs[k], u)
    batch.update(xs[:-1], us)
    assert batch.n_updates == one.n_updates == 30
    np.testing.assert_allclose(batch.matrix, one.matrix, rtol=1e-12)
    with pytest.raises(ValueError, match="shape"):
        batch.update(xs[:-1], us[:-1])


def test_episode_metrics_report_the_crlb_of_the_least_informed_direction():
    """The harness's identifiability metrics: inf (null in results.jsonl) for a pole that
    hangs at rest (no information), the CRLB of the episode's data otherwise."""
    from riskmpc.evaluation.analysis.metrics import episode_metrics
    from riskmpc.evaluation.results.trajectory import TrajectoryRecorder

    model, xs, us = record(9, TRUTH, 40)
    rest = TrajectoryRecorder(np.zeros(4), np.asarray(TRUTH))
    moved = TrajectoryRecorder(xs[0], np.asarray(TRUTH))
    for k, u in enumerate(us):
        info = {"applied_force": u, "stage_cost": 0.0, "constraint_violation": False}
        rest.add(state=np.zeros(4), info={**info, "applied_force": 0.0}, diagnostics={},
                 act_time=0.0, step_time=0.0)
        moved.add(state=xs[k + 1], info=info, diagnostics={}, act_time=0.0, step_time=0.0)
    blind = episode_metrics(rest.finish(None), model.dt, model)
    assert blind["crlb_least"] == np.inf
    m = episode_metrics(moved.finish(None), model.dt, model)
    fi = FisherInformation(model, theta=TRUTH)
    fi.update(xs[:-1], us)
    assert m["crlb_least"] == pytest.approx(fi.crlb_std[0]) and 0 < m["crlb_least"] < 0.1
    assert m["least_informed_mass"] == pytest.approx(abs(fi.least_informed_direction[0]))
    assert np.isnan(episode_metrics(moved.finish(None), model.dt)["crlb_least"])  # no model
