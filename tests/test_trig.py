"""The compiled polynomial sin / cos the kernels use instead of libm's."""

from __future__ import annotations

import numpy as np
import pytest

from riskmpc import trig
from riskmpc.jit import jit

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)


def test_sin_cos_are_accurate_and_not_finite_for_non_finite_input():
    @jit  # compiled as the kernels that use them are
    def sin_cos(a, out):
        for i in range(a.shape[0]):
            out[i, 0] = trig.sin(a[i])
            out[i, 1] = trig.cos(a[i])

    a = np.concatenate([np.random.default_rng(0).uniform(-1e4, 1e4, 100_000),
                        np.arange(-8, 9) * np.pi / 4, [0.0, -0.0, 1e-300]])
    out = np.empty((a.size, 2))
    sin_cos(a, out)
    error = np.abs(out - np.stack([np.sin(a), np.cos(a)], axis=-1))
    assert np.all(error <= 4e-16 + 4e-17 * np.abs(a)[:, None])
    sin_cos(np.array([np.nan, np.inf, -np.inf]), out[:3])
    assert not np.isfinite(out[:3]).any()
