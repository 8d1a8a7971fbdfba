"""The environment as Gymnasium and stable-baselines3 users rely on it."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from scipy import stats

import riskmpc.envs  # noqa: F401  (registers the environment)
from riskmpc.envs import ENV_ID, CartPoleModel, CartPoleParams, HiddenCartPoleEnv

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)


def rollout(env, seed, actions, options=None):
    obs, _ = env.reset(seed=seed, options=options)
    out = [obs]
    for a in actions:
        obs, *_ = env.step(np.array([a], dtype=np.float32))
        out.append(obs)
    return np.array(out), env.unwrapped.hidden_params


def test_registered_with_time_limit_and_by_module_path():
    env = gym.make(ENV_ID)
    assert env.spec.max_episode_steps == 100
    env2 = gym.make("riskmpc.envs:riskmpc/HiddenCartPole-v0")
    assert isinstance(env2.unwrapped, HiddenCartPoleEnv)
    env.reset(seed=0)
    steps = 0
    while True:
        steps += 1
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            break
    assert steps == 100 and truncated and not terminated


# Both checkers advise "a symmetric and normalized space (range=[-1, 1])" for every Box
# action space outside [-1, 1]; the paper's force is Box([-10], [10]) N by design, so that
# one advisory is expected and any other warning fails the test.
NORMALISE_ADVICE = "symmetric and normalized"


def _only_the_normalisation_advice(check) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check()
    others = [str(w.message) for w in caught if NORMALISE_ADVICE not in str(w.message)]
    assert others == []


def test_gymnasium_check_env_passes_without_other_warnings():
    from gymnasium.utils.env_checker import check_env

    _only_the_normalisation_advice(lambda: check_env(HiddenCartPoleEnv(), skip_render_check=True))
    _only_the_normalisation_advice(
        lambda: check_env(gym.make(ENV_ID, render_mode="rgb_array").unwrapped))


def test_stable_baselines3_check_env_passes():
    sb3_env_checker = pytest.importorskip("stable_baselines3.common.env_checker",
                                          reason="the rl extra is not installed")
    _only_the_normalisation_advice(lambda: sb3_env_checker.check_env(HiddenCartPoleEnv(), warn=True))


def test_spaces_and_types():
    env = HiddenCartPoleEnv()
    assert env.observation_space.dtype == np.float64 and env.observation_space.shape == (4,)
    assert env.action_space.dtype == np.float32
    np.testing.assert_array_equal(env.action_space.low, [-10.0])
    np.testing.assert_array_equal(env.action_space.high, [10.0])
    obs, info = env.reset(seed=np.int64(5))  # numpy seeds are cast to int
    assert obs.dtype == np.float64 and obs in env.observation_space
    np.testing.assert_array_equal(obs, np.zeros(4))
    obs, reward, terminated, truncated, info = env.step(np.array([1.0], dtype=np.float32))
    assert type(reward) is float and type(terminated) is bool and type(truncated) is bool
    assert obs.dtype == np.float64
    assert set(info) == {"stage_cost", "constraint_violation", "track_violation", "action_clipped",
                         "applied_force"}


def test_reward_is_minus_the_papers_stage_cost_of_the_pre_step_state():
    env = HiddenCartPoleEnv()
    obs, _ = env.reset(seed=1, options={"initial_state": [0.5, -0.2, 2.0, 1.0]})
    _, reward, _, _, info = env.step(np.array([3.0]))
    expected = 1 * 0.25 + 0.1 * 0.04 + 10 * (2.0 - math.pi) ** 2 + 0.1 * 1.0 + 0.01 * 9.0
    assert reward == pytest.approx(-expected) and info["stage_cost"] == pytest.approx(expected)


def test_same_seed_same_episode_different_seed_differs():
    env = HiddenCartPoleEnv()
    actions = np.linspace(-10, 10, 30)
    a, theta_a = rollout(env, 7, actions)
    b, theta_b = rollout(env, 7, actions)
    c, theta_c = rollout(env, 8, actions)
    np.testing.assert_array_equal(a, b)
    assert theta_a == theta_b
    assert theta_a != theta_c and not np.array_equal(a, c)
    # the noise too: the same fixed theta, the same seed => the same noise
    d, _ = rollout(env, 7, actions, options={"params": (0.2, 0.5)})
    e, _ = rollout(env, 7, actions, options={"params": (0.2, 0.5)})
    f, _ = rollout(env, 9, actions, options={"params": (0.2, 0.5)})
    np.testing.assert_array_equal(d, e)
    assert not np.array_equal(d, f)


def test_process_noise_is_gaussian_with_the_models_std():
    env = HiddenCartPoleEnv()
    model = env.model
    env.reset(seed=3, options={"params": (0.2, 0.5)})
    residuals = []
    x = np.zeros(4)
    for k in range(400):
        u = 5.0 * math.sin(0.3 * k)
        nxt, *_ = env.step(np.array([u]))
        residuals.append(nxt - model.step(x, u, (0.2, 0.5)))
        x = nxt
        if k % 100 == 99:
            x, _ = env.reset(seed=3 + k, options={"params": (0.2, 0.5)})
    r = np.array(residuals)
    assert np.all(np.abs(r.mean(axis=0)) < 4 * 0.01 / math.sqrt(len(r)))
    np.testing.assert_allclose(r.std(axis=0), 0.01, rtol=0.12)


def test_hidden_theta_never_in_observation_or_info():
    env = HiddenCartPoleEnv()
    obs, info = env.reset(seed=11)
    theta = env.hidden_params
    seen = [obs, *info.values()]
    for _ in range(20):
        obs, _, _, _, info = env.step(np.array([2.0]))
        seen += [obs, *info.values()]
    flat = np.concatenate([np.ravel(np.asarray(v, dtype=float)) for v in seen])
    for value in (theta.mass, theta.length):
        assert not np.any(np.isclose(flat, value, rtol=0, atol=1e-12))
    assert not any("param" in k or "theta" in k or "mass" in k for k in info)


def test_theta_is_uniform_over_the_prior_support():
    env = HiddenCartPoleEnv()
    env.reset(seed=2024)
    draws = []
    for _ in range(2000):
        env.reset()
        draws.append(env.hidden_params.as_array())
    draws = np.array(draws)
    m_u = (draws[:, 0] - 0.05) / 0.45
    l_u = (draws[:, 1] - 0.25) / 0.75
    assert stats.kstest(m_u, "uniform").pvalue > 0.01
    assert stats.kstest(l_u, "uniform").pvalue > 0.01
    counts, _, _ = np.histogram2d(m_u, l_u, bins=4, range=[[0, 1], [0, 1]])
    assert stats.chisquare(counts.ravel()).pvalue > 0.01  # joint: independent, uniform


def test_fixed_params_by_constructor_and_options_and_out_of_prior_is_flagged():
    env = HiddenCartPoleEnv(params=(0.3, 0.7))
    env.reset(seed=0)
    assert env.hidden_params == CartPoleParams(0.3, 0.7) and env.params_in_prior
    env.reset(seed=0, options={"params": (2.0, 3.0)})
    assert env.hidden_params == CartPoleParams(2.0, 3.0) and not env.params_in_prior


def test_constructor_kwargs_reach_the_public_model():
    env = gym.make(ENV_ID, mass_bounds=(0.1, 0.2), length_bounds=(0.3, 0.4), noise_std=0.0)
    model = env.unwrapped.model
    assert model.mass_bounds == (0.1, 0.2) and model.length_bounds == (0.3, 0.4)
    assert model.noise_std == 0.0
    env.reset(seed=0)
    assert 0.1 <= env.unwrapped.hidden_params.mass <= 0.2


def test_out_of_range_actions_are_clipped_and_flagged():
    env = HiddenCartPoleEnv(noise_std=0.0, params=(0.2, 0.5))
    env.reset(seed=0)
    a, _, _, _, info_a = env.step(np.array([25.0]))
    env.reset(seed=0)
    b, _, _, _, info_b = env.step(np.array([10.0]))
    np.testing.assert_array_equal(a, b)
    assert info_a["action_clipped"] and not info_b["action_clipped"]
    assert info_a["applied_force"] == 10.0


def test_constraint_violation_flag_uses_unwrapped_angle():
    env = HiddenCartPoleEnv(noise_std=0.0, params=(0.2, 0.5))
    env.reset(options={"initial_state": [0, 0, math.pi + 0.1, 0.5]})
    _, _, _, _, info = env.step(np.array([0.0]))
    assert info["constraint_violation"]
    env.reset(options={"initial_state": [0, 0, 0.1, 0.0]})
    _, _, _, _, info = env.step(np.array([0.0]))
    assert not info["constraint_violation"]


@pytest.mark.parametrize("action, message", [
    (np.array([np.nan]), "finite"), (np.array([np.inf]), "finite"), (-np.inf, "finite"),
    (np.array([1.0, 2.0]), "shape"), (np.zeros((1, 1)), "shape"), ("push", "action must be"),
])
def test_bad_actions_raise_and_leave_the_state_unchanged(action, message):
    env = HiddenCartPoleEnv()
    env.reset(seed=0)
    env.step(np.array([1.0]))
    before = env._state
    with pytest.raises(ValueError, match=message):
        env.step(action)
    assert env._state == before
    obs, *_ = env.step(np.array([1.0]))  # and the episode goes on
    assert np.all(np.isfinite(obs))


def test_step_before_reset_is_a_clear_error():
    with pytest.raises(RuntimeError, match="before reset"):
        HiddenCartPoleEnv().step(np.array([0.0]))
    with pytest.raises(RuntimeError, match="reset"):
        _ = HiddenCartPoleEnv().hidden_params


@pytest.mark.parametrize("kwargs, name", [
    ({"mass_bounds": (0.5, 0.05)}, "mass_bounds"), ({"mass_bounds": (0.2, 0.2)}, "mass_bounds"),
    ({"length_bounds": (-1.0, 1.0)}, "length_bounds"), ({"length_bounds": (1.0,)}, "length_bounds"),
    ({"noise_std": -0.1}, "noise_std"), ({"noise_std": float("nan")}, "noise_std"),
    ({"params": (0.0, 0.5)}, "mass"), ({"params": (0.2, -1.0)}, "length"),
    ({"params": (0.2,)}, "params"), ({"render_mode": "ascii"}, "render_mode"),
])
def test_invalid_construction_names_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        HiddenCartPoleEnv(**kwargs)


@pytest.mark.parametrize("field, value", [("cart_mass", 0.0), ("dt", -0.05), ("gravity", 0),
                                          ("force_bound", float("inf"))])
def test_invalid_model_constants_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        CartPoleModel(**{field: value})


@pytest.mark.parametrize("options, name", [
    ({"params": (0.2, 0.0)}, "length"), ({"initial_state": [0, 0, 0]}, "initial_state"),
    ({"initial_state": [0, 0, np.nan, 0]}, "initial_state"), ({"theta": (1, 1)}, "unknown reset option"),
])
def test_invalid_reset_options(options, name):
    with pytest.raises(ValueError, match=name):
        HiddenCartPoleEnv().reset(seed=0, options=options)


def test_rgb_array_rendering():
    pytest.importorskip("pygame", reason="the render extra is not installed")
    env = gym.make(ENV_ID, render_mode="rgb_array")
    env.reset(seed=0)
    frame_down = env.render()
    assert frame_down.shape == (400, 600, 3) and frame_down.dtype == np.uint8
    env.unwrapped.reset(options={"initial_state": [0, 0, math.pi, 0]})
    frame_up = env.render()
    # the pole is drawn: hanging down it is below the track, upright above it
    pole = np.all(frame_down == [202, 152, 101], axis=-1)
    assert pole[220:, :].any() and not pole[:180, :].any()
    pole = np.all(frame_up == [202, 152, 101], axis=-1)
    assert pole[:180, :].any() and not pole[220:, :].any()
    env.close()


def test_missing_pygame_names_the_extra(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pygame", None)
    env = HiddenCartPoleEnv(render_mode="rgb_array")
    env.reset(seed=0)
    with pytest.raises(gym.error.DependencyNotInstalled, match=r"riskmpc\[render\]"):
        env.render()
