"""ParticleFilter mechanics: compiled kernel vs the NumPy dynamics, determinism, weights,
degenerate observations, bad inputs and the posterior summaries."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest

import riskmpc.envs  # noqa: F401  (registers the environment)
from riskmpc.agents.estimation import ParticleFilter, kernels
from riskmpc.envs.model import CartPoleModel

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

MODEL = CartPoleModel()


def rollout(params, steps, seed, model_kwargs=None, amplitude=5.0):
    """Transitions ``(x_prev, u, x)`` of the env under uniform random forces."""
    env = gym.make("riskmpc/HiddenCartPole-v0", **(model_kwargs or {}))
    x, _ = env.reset(seed=seed, options={"params": params})
    rng = np.random.default_rng([seed, 9])
    out = []
    for _ in range(steps):
        u = rng.uniform(-amplitude, amplitude)
        nxt, *_ = env.step(np.array([u]))
        out.append((x, u, nxt))
        x = nxt
    return out


def run(pf, transitions):
    return [pf.update(*t) for t in transitions]


def test_kernel_residuals_equal_the_numpy_dynamics():
    rng = np.random.default_rng(0)
    particles = MODEL.sample_prior(rng, 500)
    x_prev, x = rng.normal(size=4) * [1, 2, 3, 4], rng.normal(size=4)
    params = kernels.move_params(MODEL, 1.0, np.zeros(2))
    moved, d2, d2_min = kernels.jitter_and_residuals(
        params, particles, np.full(500, 1 / 500), np.zeros(500, bool), np.zeros((500, 2)),
        x_prev.tolist(), 3.7, x.tolist())
    assert np.array_equal(moved, particles)
    reference = np.sum((x - MODEL.step(x_prev, 3.7, particles)) ** 2, axis=-1) / MODEL.noise_std ** 2
    np.testing.assert_allclose(d2, reference, rtol=1e-12)
    assert d2_min == d2.min()


def test_kernel_jitter_is_the_documented_liu_west_move():
    rng = np.random.default_rng(1)
    n, a = 400, 0.9
    particles = rng.uniform([0.1, 0.3], [0.2, 0.4], (n, 2))
    weights = rng.dirichlet(np.ones(n))
    copies = rng.random(n) < 0.5
    z = rng.standard_normal((n, 2))
    floor = np.array([1e-3, 2e-3])
    moved, _, _ = kernels.jitter_and_residuals(kernels.move_params(MODEL, a, floor), particles,
                                               weights, copies, z, [0.0] * 4, 0.0, [0.0] * 4)
    mean = weights @ particles
    cov = ((particles - mean) * weights[:, None]).T @ (particles - mean)
    chol = np.linalg.cholesky((1 - a * a) * cov + np.diag(floor ** 2))
    expected = np.where(copies[:, None], mean + a * (particles - mean) + z @ chol.T,
                        particles + floor * z)  # all inside the box: no reflection
    np.testing.assert_allclose(moved, expected, rtol=1e-12, atol=1e-15)


def test_without_jitter_the_cloud_only_resamples():
    pf = ParticleFilter(MODEL, 300, rng=np.random.default_rng(3), jitter_std=0.0,
                        jitter_shrinkage=1.0)
    start = {tuple(p) for p in pf.particles}
    run(pf, rollout((0.2, 0.5), 10, 3))
    assert {tuple(p) for p in pf.particles} <= start and np.all(np.isfinite(pf.particles))


def test_same_seed_gives_the_same_cloud():
    data = rollout((0.2, 0.5), 20, 0)
    a = ParticleFilter(MODEL, rng=np.random.default_rng(5))
    b = ParticleFilter(MODEL, rng=np.random.default_rng(5))
    c = ParticleFilter(MODEL, rng=np.random.default_rng(6))
    assert run(a, data) == run(b, data)
    assert np.array_equal(a.particles, b.particles) and np.array_equal(a.weights, b.weights)
    run(c, data)
    assert not np.array_equal(a.particles, c.particles)


@pytest.mark.parametrize("threshold", [None, 0.5])
def test_weights_and_ess_are_consistent(threshold):
    pf = ParticleFilter(MODEL, 500, rng=np.random.default_rng(2), ess_threshold=threshold,
                        tempering_ess=None)  # tempering would keep the ESS above N / 2
    seen = set()
    for transition in rollout((0.3, 0.7), 30, 1):
        step = pf.update(*transition)
        seen.add(step.resampled)
        assert 1.0 <= step.ess <= 500 and np.isfinite(step.log_evidence)
        assert pf.weights.sum() == pytest.approx(1.0, abs=1e-12)
        assert np.all(MODEL.in_support(pf.particles))
        if threshold is None:
            assert step.resampled
        elif not step.degenerate:
            assert step.resampled == (step.ess < threshold * 500)
        assert np.allclose(pf.weights, 1 / 500) == step.resampled
    assert seen == ({True} if threshold is None else {True, False})


def test_an_informative_observation_is_tempered_in_stages():
    """The first push from rest: the likelihood is a ridge far narrower than the particle
    spacing. Tempering keeps the ESS at N / 2 and spreads the cloud over the ridge."""
    data = rollout((0.2, 0.5), 1, 8)
    plain = ParticleFilter(MODEL, rng=np.random.default_rng(9), tempering_ess=None)
    tempered = ParticleFilter(MODEL, rng=np.random.default_rng(9))
    one, staged = plain.update(*data[0]), tempered.update(*data[0])
    assert one.stages == 1 and one.ess < 500
    assert staged.stages > 1 and staged.ess >= 500 and staged.tempering == 1.0
    assert (tempered.diagnostics()["survivors"]
            > 2 * plain.diagnostics()["survivors"])
    # both estimate the same evidence log p(x_1 | x_0)
    assert staged.log_evidence == pytest.approx(one.log_evidence, abs=0.5)


def test_log_likelihoods_near_minus_1e4_normalise_to_finite_weights():
    d2 = 2e4 + np.array([0.0, 1.0, 2.0, 50.0])  # log-likelihoods ~ -1e4
    log_w, w = np.empty(4), np.empty(4)
    ess, log_sum = kernels.normalise(np.full(4, -np.log(4)), d2, 1.0, log_w, w)
    expected = np.exp(-0.5 * (d2 - d2[0]))
    np.testing.assert_allclose(w, expected / expected.sum(), rtol=1e-12)
    assert np.all(np.isfinite(log_w)) and 1.0 <= ess <= 4.0
    assert log_sum == pytest.approx(-1e4 + np.log(expected.sum() / 4), rel=1e-12)


def test_an_observation_no_particle_explains_is_flagged_and_stays_finite():
    pf = ParticleFilter(MODEL, rng=np.random.default_rng(3))
    x_prev = np.zeros(4)
    step = pf.update(x_prev, 5.0, x_prev + 1.0)  # 100 sigma off on every component
    assert step.degenerate and 0.0 < step.tempering < 1.0 and np.isfinite(step.log_evidence)
    assert np.all(np.isfinite(pf.weights)) and np.all(np.isfinite(pf.particles))
    huge = pf.update(x_prev, 5.0, np.full(4, 1e200))  # residuals overflow to inf
    assert huge.degenerate and np.isfinite(huge.log_evidence) and np.isfinite(huge.ess)
    assert pf.diagnostics()["n_degenerate"] == 2


def test_truth_outside_the_support_stays_finite_and_leans_on_the_boundary():
    pf = ParticleFilter(MODEL, rng=np.random.default_rng(4))
    steps = run(pf, rollout((0.2, 1.6), 100, 2))  # l far above the prior's 1.0 m
    assert any(s.degenerate for s in steps)
    assert all(np.isfinite(s.log_evidence) and 1.0 <= s.ess for s in steps)
    assert np.all(MODEL.in_support(pf.particles))
    assert pf.mean()[1] > 0.95 * MODEL.length_bounds[1]


def test_recovers_after_the_plant_changes():
    """theta jumps from (0.1, 0.3) to (0.4, 0.8): the degenerate steps redraw part of the
    cloud from the prior, and the filter finds the new theta."""
    pf = ParticleFilter(MODEL, rng=np.random.default_rng(5))
    run(pf, rollout((0.1, 0.3), 40, 3))
    assert np.allclose(pf.mean(), (0.1, 0.3), rtol=0.1)
    steps = run(pf, rollout((0.4, 0.8), 100, 4))
    assert steps[0].degenerate
    assert np.allclose(pf.mean(), (0.4, 0.8), rtol=0.1)


@pytest.mark.parametrize("args,match", [
    ((np.array([0, 0, np.nan, 0]), 1.0, np.zeros(4)), "x_prev"),
    ((np.zeros(4), np.inf, np.zeros(4)), "u_prev"),
    ((np.zeros(4), 1.0, np.array([0, 0, 0, np.inf])), "x must"),
    ((np.zeros(3), 1.0, np.zeros(4)), "x_prev"),
    ((np.zeros(4), [1.0, 2.0], np.zeros(4)), "u_prev"),
])
def test_bad_observation_or_action_raises_and_leaves_the_filter_untouched(args, match):
    pf = ParticleFilter(MODEL, 200, rng=np.random.default_rng(6))
    run(pf, rollout((0.2, 0.5), 3, 5))
    twin = copy.deepcopy(pf)
    with pytest.raises(ValueError, match=match):
        pf.update(*args)
    good = rollout((0.2, 0.5), 1, 6)[0]
    assert pf.update(*good) == twin.update(*good)
    assert np.array_equal(pf.particles, twin.particles)


@pytest.mark.parametrize("kwargs,match", [
    ({"model": CartPoleModel(noise_std=0.0)}, "needs noise"),
    ({"n_particles": 1}, "n_particles"),
    ({"rng": 0}, "Generator"),
    ({"jitter_std": -1.0}, "jitter_std"),
    ({"jitter_shrinkage": 0.0}, "jitter_shrinkage"),
    ({"resampling": "bogus"}, "unknown resampling"),
    ({"ess_threshold": 1.5}, "ess_threshold"),
    ({"redraw_fraction": 2.0}, "redraw_fraction"),
    ({"tempering_ess": 1.0}, "tempering_ess"),
    ({"max_stages": 0}, "max_stages"),
])
def test_bad_configuration_raises_value_error(kwargs, match):
    args = {"model": MODEL, "n_particles": 100, "rng": np.random.default_rng(0)} | kwargs
    with pytest.raises(ValueError, match=match):
        ParticleFilter(args.pop("model"), args.pop("n_particles"), **args)


def test_summaries_and_sampling():
    pf = ParticleFilter(MODEL, 2000, rng=np.random.default_rng(7))
    # the fresh cloud is uniform on the prior box: known mean, covariance and quantiles
    low, width = MODEL.prior_low, MODEL.prior_high - MODEL.prior_low
    assert np.allclose(pf.mean(), low + width / 2, atol=0.02 * width.max())
    assert np.allclose(pf.covariance(), np.diag(width ** 2 / 12), atol=0.1 * (width ** 2 / 12).max())
    q = pf.quantile([0.1, 0.5, 0.9])
    assert q.shape == (3, 2) and np.all(np.diff(q, axis=0) > 0)
    for d in range(2):
        np.testing.assert_array_equal(q[:, d], np.quantile(pf.particles[:, d], [0.1, 0.5, 0.9],
                                                           method="inverted_cdf"))
    assert pf.quantile(0.5).shape == (2,) and pf.quantile(np.full((2, 3), 0.5)).shape == (2, 3, 2)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        pf.quantile(1.5)
    draws = pf.sample(50, np.random.default_rng(1))
    assert draws.shape == (50, 2)
    assert np.array_equal(draws, pf.sample(50, np.random.default_rng(1)))
    assert (draws[:, None, :] == pf.particles[None]).all(-1).any(-1).all()
    diag = pf.diagnostics()
    assert {"ess", "resampled", "degenerate", "n_degenerate", "n_updates", "log_evidence",
            "survivors", "mean", "std"} <= set(diag)


def test_reset_draws_a_fresh_prior_cloud():
    pf = ParticleFilter(MODEL, 300, rng=np.random.default_rng(8))
    run(pf, rollout((0.2, 0.5), 30, 7))
    pf.reset(np.random.default_rng(8))
    fresh = ParticleFilter(MODEL, 300, rng=np.random.default_rng(8))
    assert np.array_equal(pf.particles, fresh.particles)
    assert pf.diagnostics()["n_updates"] == 0


def test_degeneracy_threshold_is_the_chi2_4_quantile():
    from scipy.stats import chi2

    from riskmpc.agents.estimation.particle_filter import DEGENERACY_D2, _chi2_4_isf

    assert DEGENERACY_D2 == pytest.approx(chi2.isf(1e-6, df=4), rel=1e-14)
    for p in (0.5, 1e-3, 1e-12):
        assert _chi2_4_isf(p) == pytest.approx(chi2.isf(p, df=4), rel=1e-12)
