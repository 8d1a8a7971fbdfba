"""Resampling schemes: unbiased offspring counts, round-off safety, input checks."""

from __future__ import annotations

import numpy as np
import pytest

from riskmpc.agents.estimation import RESAMPLING_SCHEMES, resample
from riskmpc.agents.estimation.resampling import invert_cdf

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

SCHEMES = sorted(RESAMPLING_SCHEMES)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_expected_offspring_counts_are_n_times_the_weights(scheme):
    rng = np.random.default_rng(0)
    weights = rng.dirichlet(np.full(20, 0.5))
    n, repeats = 50, 4000
    counts = np.zeros(20)
    for _ in range(repeats):
        counts += np.bincount(resample(weights, n, rng, scheme), minlength=20)
    mean = counts / repeats
    # the multinomial variance n w (1 - w) bounds every scheme's; 5 standard errors
    tolerance = 5.0 * np.sqrt(n * weights * (1.0 - weights) / repeats) + 1e-12
    assert np.all(np.abs(mean - n * weights) <= tolerance)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_offspring_are_valid_indices(scheme):
    rng = np.random.default_rng(1)
    weights = np.array([0.0, 0.5, 0.0, 0.5, 0.0])
    idx = resample(weights, 1000, rng, scheme)
    assert idx.shape == (1000,) and set(np.unique(idx)) <= {1, 3}
    assert np.array_equal(resample([0.0, 0.0, 1.0], 7, rng, scheme), np.full(7, 2))


def test_low_variance_schemes_keep_the_integer_part():
    """Systematic and residual resampling give particle i at least floor(n w_i)
    offspring (systematic: floor or ceil of n w_i exactly)."""
    rng = np.random.default_rng(2)
    weights = rng.dirichlet(np.ones(10))
    floor = np.floor(100 * weights)
    for _ in range(200):
        for scheme in ("systematic", "residual"):
            counts = np.bincount(resample(weights, 100, rng, scheme), minlength=10)
            assert np.all(counts >= floor)
        counts = np.bincount(resample(weights, 100, rng, "systematic"), minlength=10)
        assert np.all(counts <= floor + 1)


def test_round_off_in_the_cumulative_weights_cannot_index_out_of_range():
    weights = np.full(3, 1.0 / 3.0) * (1.0 - 1e-15)  # cumsum ends just below 1
    positions = np.array([0.0, 0.5, np.nextafter(1.0, 0.0)])
    assert np.array_equal(invert_cdf(weights, positions), [0, 1, 2])
    tiny = np.full(1000, 1e-3)
    tiny[-1] = 0.0  # sums to 0.999: the last cdf value is forced to 1
    assert invert_cdf(tiny, np.array([0.9999])).max() <= 999


def test_same_generator_state_gives_the_same_offspring():
    weights = np.random.default_rng(3).dirichlet(np.ones(30))
    for scheme in SCHEMES:
        a = resample(weights, 30, np.random.default_rng(7), scheme)
        b = resample(weights, 30, np.random.default_rng(7), scheme)
        assert np.array_equal(a, b)


@pytest.mark.parametrize("weights,n,rng,scheme,match", [
    ([0.5, np.nan], 2, np.random.default_rng(0), "systematic", "finite"),
    ([0.5, -0.1], 2, np.random.default_rng(0), "systematic", ">= 0"),
    ([0.0, 0.0], 2, np.random.default_rng(0), "systematic", "sum to 0"),
    ([], 2, np.random.default_rng(0), "systematic", "shape"),
    ([1.0], 0, np.random.default_rng(0), "systematic", "positive integer"),
    ([1.0], 2, np.random.default_rng(0), "bogus", "unknown resampling scheme"),
    ([1.0], 2, 42, "systematic", "Generator"),
])
def test_bad_input_raises_value_error(weights, n, rng, scheme, match):
    with pytest.raises(ValueError, match=match):
        resample(weights, n, rng, scheme)
