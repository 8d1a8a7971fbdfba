"""Physics oracles for the one implementation of the paper's cart-pole dynamics."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from riskmpc.envs import (
    CartPoleModel,
    derivatives,
    mechanical_energy,
    rk4_step,
    rk4_step_scalar,
    upright_linearization,
)

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

THETA = np.array([0.2, 0.5])


def _energy_drift(dt: float, horizon: float = 5.0) -> float:
    x = np.array([0.0, 0.0, 2.0, 0.0])  # a large swing, u = 0
    e0 = mechanical_energy(x, THETA)
    for _ in range(round(horizon / dt)):
        x = rk4_step(x, 0.0, THETA, dt)
    return abs(float(mechanical_energy(x, THETA) - e0))


def test_energy_conserved_up_to_rk4_error():
    drift = _energy_drift(0.05)
    e_scale = THETA[0] * 9.81 * THETA[1]  # m g l, about 1 J
    assert drift < 1e-3 * e_scale


def test_halving_dt_shrinks_energy_drift_by_at_least_2_to_the_4():
    # Measured: about 2^4.8 (28-31) for this system, a little better than the order-4
    # bound, because the leading energy-error term of RK4 partly cancels over a swing.
    ratio = _energy_drift(0.05) / _energy_drift(0.025)
    assert 14.0 < ratio < 40.0, ratio


def test_rk4_global_error_is_fourth_order():
    def run(dt):
        x = np.array([0.0, 0.0, 2.0, 0.0])
        for _ in range(round(1.0 / dt)):
            x = rk4_step(x, 0.0, THETA, dt)
        return x

    ref = run(0.0025 / 8)
    ratio = np.linalg.norm(run(0.005) - ref) / np.linalg.norm(run(0.0025) - ref)
    assert 12.0 < ratio < 20.0, ratio  # 2^4 = 16


@pytest.mark.parametrize("q", [0.0, math.pi])
def test_both_equilibria_stay_put(q):
    x0 = np.array([0.3, 0.0, q, 0.0])
    x = x0
    for _ in range(20):  # the upright is unstable: round-off grows like exp(4.9 t)
        x = rk4_step(x, 0.0, THETA, 0.05)
    np.testing.assert_allclose(x, x0, atol=1e-12)


@pytest.mark.parametrize("theta", [(0.2, 0.5), (0.05, 0.25), (0.5, 1.0)])
def test_jacobian_at_upright_equals_hand_derived_linearisation(theta):
    a_ref, b_ref = upright_linearization(theta)
    x_eq = np.array([0.0, 0.0, math.pi, 0.0])
    h = 1e-6
    a = np.empty((4, 4))
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        a[:, j] = (derivatives(x_eq + e, 0.0, theta) - derivatives(x_eq - e, 0.0, theta)) / (2 * h)
    b = (derivatives(x_eq, h, theta) - derivatives(x_eq, -h, theta)) / (2 * h)
    np.testing.assert_allclose(a, a_ref, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(b, b_ref, rtol=1e-6, atol=1e-8)


def test_batched_dynamics_equal_a_loop_over_single_states():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(7, 5, 4)) * [1, 2, 3, 4]
    u = rng.uniform(-10, 10, size=(7, 5))
    theta = np.column_stack([rng.uniform(0.05, 0.5, 5), rng.uniform(0.25, 1.0, 5)])  # (5, 2)
    f_batch = derivatives(x, u, theta)
    x_next = rk4_step(x, u, theta, 0.05)
    assert f_batch.shape == x_next.shape == (7, 5, 4)
    for i in range(7):
        for j in range(5):
            np.testing.assert_allclose(f_batch[i, j], derivatives(x[i, j], u[i, j], theta[j]), rtol=1e-14)
            np.testing.assert_allclose(x_next[i, j], rk4_step(x[i, j], u[i, j], theta[j], 0.05), rtol=1e-14)
            scalar = rk4_step_scalar(tuple(x[i, j]), float(u[i, j]), *theta[j], 0.05)
            np.testing.assert_allclose(scalar, x_next[i, j], rtol=1e-13, atol=1e-13)


def test_one_state_against_many_particles_broadcasts():
    theta = np.random.default_rng(0).uniform([0.05, 0.25], [0.5, 1.0], size=(1000, 2))
    out = rk4_step(np.array([0.0, 0.1, 0.5, -0.2]), 3.0, theta, 0.05)
    assert out.shape == (1000, 4)
    np.testing.assert_allclose(out[17], rk4_step(np.array([0.0, 0.1, 0.5, -0.2]), 3.0, theta[17], 0.05))


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 4\)"):
        derivatives(np.zeros(3), 0.0, THETA)
    with pytest.raises(ValueError, match=r"theta must have shape \(\.\.\., 2\)"):
        rk4_step(np.zeros(4), 0.0, np.ones(3), 0.05)


def test_stage_cost_is_the_papers():
    model = CartPoleModel()
    x = np.array([1.0, 2.0, 0.0, 3.0])
    expected = 1.0 * 1 + 0.1 * 4 + 10.0 * math.pi ** 2 + 0.1 * 9 + 0.01 * 25
    assert model.stage_cost(x, 5.0) == pytest.approx(expected)
    assert model.stage_cost_scalar(tuple(x), 5.0) == pytest.approx(expected)
    assert model.stage_cost(np.array(model.target), 0.0) == 0.0
    batch = model.stage_cost(np.stack([x, x]), np.array([5.0, 0.0]))
    assert batch.shape == (2,) and batch[0] == pytest.approx(expected)


finite = st.floats(-50, 50, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(x=st.tuples(finite, finite, st.floats(-20, 20), finite), u=st.floats(-10, 10),
       m=st.floats(0.05, 0.5), l=st.floats(0.25, 1.0))
def test_finite_in_finite_out(x, u, m, l):
    out = rk4_step(np.array(x), u, np.array([m, l]), 0.05)
    assert np.all(np.isfinite(out))
    assert np.all(np.isfinite(derivatives(np.array(x), u, np.array([m, l]))))
