"""The native vector env: ``gym.make_vec("riskmpc/HiddenCartPole-v0", num_envs=N)`` is N
single envs, bit for bit.

The reference is Gymnasium's own ``SyncVectorEnv`` over ``gym.make`` single envs (seeds
``seed + i``, next-step autoreset, infos with ``_key`` masks) and, once, N single envs
stepped by hand; every comparison is exact (``tobytes``), observations, rewards,
terminations, truncations, infos and the hidden theta alike.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import riskmpc.envs  # noqa: F401  (registers the environment)
from riskmpc.envs import ENV_ID, MAX_EPISODE_STEPS, CartPoleModel, CartPoleParams, vector
from riskmpc.envs.dynamics import rk4_step_scalar
from riskmpc.envs.vector import HiddenCartPoleVectorEnv

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

INFO_KEYS = {"stage_cost", "constraint_violation", "track_violation", "action_clipped",
             "applied_force"}
SETTINGS = {
    "paper": {},
    "track-schedule": {"track_limit": 0.4, "terminate_on_track_limit": True,
                       "param_schedule": [(1.0, (0.45, 0.3)), (2.0, (0.1, 0.9))]},
    "fixed-noiseless": {"params": (0.2, 0.5), "noise_std": 0.0, "force_limit": 4.0},
}


def _native(n: int, **kwargs) -> HiddenCartPoleVectorEnv:
    return gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", **kwargs)


def _sync(n: int, **kwargs) -> gym.vector.SyncVectorEnv:
    return gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="sync", **kwargs)


def _same(a, b, what: str = "") -> None:
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape, (what, a.dtype, b.dtype, a.shape, b.shape)
    assert a.tobytes() == b.tobytes(), (what, a, b)


def _same_step(x: tuple, y: tuple, k: int) -> None:
    for name, a, b in zip(("obs", "reward", "terminated", "truncated"), x[:4], y[:4], strict=True):
        _same(a, b, f"step {k} {name}")
    assert x[4].keys() == y[4].keys(), (k, x[4].keys(), y[4].keys())
    for key in x[4]:
        _same(x[4][key], y[4][key], f"step {k} info {key}")


def _same_theta(native, sync) -> None:
    assert native.hidden_params == sync.get_attr("hidden_params")
    assert native.initial_params == sync.get_attr("initial_params")
    _same(native.params_in_prior, np.array(sync.get_attr("params_in_prior")))


def _pushes(steps: int, n: int, seed: int = 0, scale: float = 15.0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-scale, scale, (steps, n, 1)).astype(np.float32)


@pytest.mark.parametrize("name", SETTINGS)
def test_equals_sync_vector_env_of_single_envs_across_autoresets(name):
    kwargs, n = SETTINGS[name], 4
    native, sync = _native(n, **kwargs), _sync(n, **kwargs)
    obs_a, info_a = native.reset(seed=11)
    obs_b, info_b = sync.reset(seed=11)
    _same(obs_a, obs_b)
    assert info_a == info_b == {}
    _same_theta(native, sync)
    ended = 0
    for k, action in enumerate(_pushes(2 * MAX_EPISODE_STEPS + 30, n)):
        x, y = native.step(action), sync.step(action)
        _same_step(x, y, k)
        _same_theta(native, sync)
        ended += int(np.sum(x[2] | x[3]))
    assert ended >= 2 * n  # every env was autoreset at least twice
    if name == "track-schedule":
        assert ended > 2 * n  # terminations off the track, at different times


def test_each_env_is_a_single_env_seeded_seed_plus_i():
    n, seed = 3, 40
    native = _native(n)
    singles = [gym.make(ENV_ID) for _ in range(n)]
    obs, _ = native.reset(seed=seed)
    for i, env in enumerate(singles):
        _same(obs[i], env.reset(seed=seed + i)[0])
    done = [False] * n
    for k, action in enumerate(_pushes(MAX_EPISODE_STEPS + 5, n, seed=1)):
        x = native.step(action)
        for i, env in enumerate(singles):
            if done[i]:  # next-step autoreset: the single env's reset(), reward 0
                ref = (env.reset()[0], 0.0, False, False)
            else:
                ref = env.step(action[i])[:4]
            for a, b in zip((x[0][i], x[1][i], x[2][i], x[3][i]), ref, strict=False):
                _same(a, np.asarray(b, dtype=np.asarray(a).dtype), f"step {k} env {i}")
            assert native.hidden_params[i] == env.unwrapped.hidden_params
            done[i] = bool(x[2][i] or x[3][i])


def test_autoreset_is_next_step():
    n = 3
    env = _native(n)
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    env.reset(seed=5)
    first = env.hidden_params
    for _ in range(MAX_EPISODE_STEPS - 1):
        assert not env.step(np.ones((n, 1), np.float32))[3].any()
    obs, reward, terminated, truncated, info = env.step(np.ones((n, 1), np.float32))
    assert truncated.all() and not terminated.any() and (reward < 0).all()
    assert env.hidden_params == first  # theta stays until the reset
    obs, reward, terminated, truncated, info = env.step(np.full((n, 1), 1e6, np.float32))
    _same(obs, np.zeros((n, 4)))  # the first observation; the action was not applied
    _same(reward, np.zeros(n))
    assert not terminated.any() and not truncated.any() and info == {}
    assert env.hidden_params != first  # theta drawn afresh
    for _ in range(MAX_EPISODE_STEPS - 1):
        assert not env.step(np.zeros(n))[3].any()
    assert env.step(np.zeros(n))[3].all()  # 100 steps again


def test_reset_seed_list_options_and_reset_mask_match_sync():
    n = 3
    native, sync = _native(n), _sync(n)
    opts = {"params": (0.3, 0.7), "initial_state": [0.0, 0.0, 3.0, 0.0]}
    _same(native.reset(seed=[7, None, 9], options=dict(opts))[0], np.array([[0.0, 0.0, 3.0, 0.0]] * n))
    assert native.hidden_params == (CartPoleParams(0.3, 0.7),) * n
    assert native.np_random_seed[0::2] == (7, 9)
    native.reset(seed=[7, 8, 9], options=dict(opts))
    sync.reset(seed=[7, 8, 9], options=dict(opts))
    _same_theta(native, sync)
    assert native.np_random_seed == sync.np_random_seed == (7, 8, 9)
    actions = _pushes(60, n, seed=2)
    for k in range(20):
        _same_step(native.step(actions[k]), sync.step(actions[k]), k)
    mask = np.array([False, True, False])
    _same(native.reset(seed=3, options={"reset_mask": mask.copy()})[0],
          sync.reset(seed=3, options={"reset_mask": mask.copy()})[0])
    _same_theta(native, sync)
    native.reset(options={"reset_mask": ~mask})  # mid-episode, unseeded: generators go on
    sync.reset(options={"reset_mask": ~mask})
    _same_theta(native, sync)
    for k in range(20, 60):
        _same_step(native.step(actions[k]), sync.step(actions[k]), k)


def test_per_env_reset_options():
    n = 2
    env = _native(n)
    params = [(0.1, 0.3), (0.4, 0.9)]
    x0 = np.array([[0.1, 0.0, 3.0, 0.0], [0.0, 0.2, 0.0, -1.0]])
    obs, _ = env.reset(seed=0, options={"params": params, "initial_state": x0})
    _same(obs, x0)
    assert env.hidden_params == tuple(CartPoleParams(*p) for p in params)
    env.reset(options={"params": [CartPoleParams(0.2, 0.5)] * n})
    assert env.hidden_params == (CartPoleParams(0.2, 0.5),) * n
    for _ in range(2):  # an autoreset draws from the prior again
        env.step(np.zeros(n))


def test_drawing_from_np_random_between_steps_matches_sync():
    n = 2
    native, sync = _native(n), _sync(n)
    native.reset(seed=21)
    sync.reset(seed=21)
    actions = _pushes(150, n, seed=3)
    for k, action in enumerate(actions):
        if k in (10, 99, 120):
            _same(native.np_random[1].random(3), sync.np_random[1].random(3), f"draw {k}")
        _same_step(native.step(action), sync.step(action), k)


def test_spaces_and_registration():
    n = 5
    env = _native(n)
    single = gym.make(ENV_ID)
    assert isinstance(env, HiddenCartPoleVectorEnv) and env.num_envs == n
    assert isinstance(gym.make_vec(ENV_ID, num_envs=2), HiddenCartPoleVectorEnv)  # the default mode
    assert env.max_episode_steps == MAX_EPISODE_STEPS and env.spec.id == ENV_ID
    assert env.single_action_space == single.action_space
    assert env.single_observation_space == single.observation_space
    assert env.action_space.shape == (n, 1) and env.action_space.dtype == np.float32
    assert env.observation_space.shape == (n, 4) and env.observation_space.dtype == np.float64
    assert env.unwrapped.model == single.unwrapped.model
    assert riskmpc.envs.HiddenCartPoleVectorEnv is HiddenCartPoleVectorEnv
    assert _native(2, force_limit=3.0).action_space.high.max() == np.float32(3.0)
    assert HiddenCartPoleVectorEnv(2).max_episode_steps is None  # built directly: no limit


def test_checker_style_determinism_and_contents():
    n = 3
    env = _native(n)
    obs, info = env.reset(seed=123)
    assert env.observation_space.contains(obs) and info == {}
    actions = [env.action_space.sample() for _ in range(30)]
    first = [env.step(a) for a in actions]
    env.reset(seed=123)
    for k, (a, x) in enumerate(zip(actions, first, strict=False)):
        y = env.step(a)
        _same_step(x, y, k)
        obs, reward, terminated, truncated, info = y
        assert env.observation_space.contains(obs)
        assert reward.dtype == np.float64 and reward.shape == (n,)
        assert terminated.dtype == truncated.dtype == np.bool_
        assert set(info) == INFO_KEYS | {f"_{k}" for k in INFO_KEYS}
        assert all(info[key].shape == (n,) for key in info)
    env.reset(seed=124)
    assert env.step(actions[0])[0].tobytes() != first[0][0].tobytes()
    env.reset(seed=123)  # what step returns is the caller's: changing it changes nothing
    for k, (a, x) in enumerate(zip(actions, first, strict=False)):
        y = env.step(a)
        _same_step(x, y, k)
        for array in (*y[:4], *y[4].values()):
            array[...] = 1
    env.close()


def test_theta_is_hidden():
    env = _native(4)
    with pytest.raises(RuntimeError, match="call env.reset"):
        env.hidden_params  # noqa: B018
    obs, info = env.reset(seed=0)
    assert obs.shape == (4, 4) and info == {}
    _same(obs, np.zeros((4, 4)))  # the state and nothing else
    obs, *_, info = env.step(np.zeros(4))
    assert set(info) == INFO_KEYS | {f"_{k}" for k in INFO_KEYS}
    thetas = np.array([[p.mass, p.length] for p in env.hidden_params])
    assert len({tuple(t) for t in thetas}) == 4 and env.model.in_support(thetas).all()
    for value in info.values():
        assert not np.isin(thetas, value).any()


def test_kernel_is_the_scalar_step_and_cost_bit_for_bit():
    """The compiled row step against ``rk4_step_scalar`` and ``stage_cost_scalar`` on random
    states. NumPy's array cost (``d * d``) differs from the scalar one (libm's ``pow``) in
    the last bit in about 7 of 10,000 rows; a kernel that squared as ``d * d`` would fail
    here with probability 1 - 1e-6."""
    rows = 20000
    rng = np.random.default_rng(0)
    model = CartPoleModel(noise_std=0.0)
    state = rng.normal(0, [2.0, 3.0, 4.0, 8.0], (rows, 4))
    theta = model.sample_prior(rng, rows)
    u_raw = rng.uniform(-14, 14, rows)
    out, floats = np.empty((rows, 4)), np.empty((3, rows))
    bools = np.empty((5, rows), dtype=np.bool_)
    status = vector._step_rows(state, u_raw, theta, np.zeros((rows, 1, 4)),
                               np.zeros(rows, dtype=np.int64), np.zeros(rows, dtype=np.bool_),
                               np.zeros(rows, dtype=np.int64),
                               vector.step_constants(model, False, None), out, floats, bools)
    assert status == 0
    u = np.clip(u_raw, -10, 10)
    ref_cost = np.array([model.stage_cost_scalar(tuple(x), v)
                         for x, v in zip(state.tolist(), u.tolist(), strict=True)])
    ref_next = np.array([rk4_step_scalar(tuple(x), v, m, l, model.dt)
                         for x, v, (m, l) in zip(state.tolist(), u.tolist(), theta.tolist(), strict=True)])
    _same(floats[vector.F_COST], ref_cost)
    _same(out, ref_next)
    _same(floats[vector.F_FORCE], u)
    _same(bools[vector.B_CLIPPED], u != u_raw)
    assert (model.stage_cost(state, u) != ref_cost).any()  # the check above can fail


def _one_line_error(exc_type, match, fn, *args, **kwargs) -> None:
    with pytest.raises(exc_type, match=match) as info:
        fn(*args, **kwargs)
    assert "\n" not in str(info.value), str(info.value)


@pytest.mark.parametrize("kwargs, match", [
    ({"num_envs": 0}, "num_envs must be an integer >= 1, got 0"),
    ({"num_envs": -3}, "num_envs must be an integer >= 1"),
    ({"num_envs": 2.5}, "num_envs must be an integer >= 1"),
    ({"num_envs": True}, "num_envs must be an integer >= 1"),
    ({"num_envs": 2, "max_episode_steps": 0}, "max_episode_steps must be an integer >= 1"),
    ({"num_envs": 2, "render_mode": "human"}, "render_mode must be one of"),
    ({"num_envs": 2, "terminate_on_track_limit": True}, "needs a track_limit"),
    ({"num_envs": 2, "params": (0.2, -1.0)}, "params: length must be a finite positive"),
    ({"num_envs": 2, "force_limit": 0}, "force_limit must be a finite positive"),
    ({"num_envs": 2, "model": CartPoleModel(), "noise_std": 0.1}, "give either model or"),
])
def test_bad_constructor_arguments(kwargs, match):
    _one_line_error(ValueError, match, HiddenCartPoleVectorEnv, **kwargs)


def test_make_vec_rejects_a_bad_num_envs_and_unknown_arguments():
    _one_line_error(ValueError, "num_envs must be an integer >= 1", _native, 0)
    _one_line_error(TypeError, r"unknown argument\(s\) \['track'\]", _native, 2, track=1.0)


def test_bad_reset_and_step_arguments_change_nothing():
    n = 2
    env, ref = _native(n), _native(n)
    _one_line_error(RuntimeError, "before reset", env.step, np.zeros(n))
    env.reset(seed=1)
    ref.reset(seed=1)
    for args, kwargs, match in [
        ((), {"seed": "1"}, "seed must be an integer or None"),
        ((), {"seed": [1, 2, 3]}, "num_envs = 2 entries, got 3"),
        ((), {"options": {"param": (0.2, 0.5)}}, "unknown reset option"),
        ((), {"options": {"params": [(0.2, 0.5)] * 3}}, r"shape \(2,\) or \(num_envs = 2, 2\)"),
        ((), {"options": {"params": [(0.2, 0.5), (0.2, -1.0)]}}, "length must be a finite"),
        ((), {"options": {"initial_state": [0.0, np.nan, 0.0, 0.0]}}, "4 finite numbers"),
        ((), {"options": {"reset_mask": [True, False]}}, "reset_mask'] must be a bool array"),
        ((), {"options": {"reset_mask": np.zeros(n, dtype=bool)}}, "at least one True"),
    ]:
        _one_line_error(ValueError, match, env.reset, *args, **kwargs)
    for actions, match in [
        (np.zeros((n, 2)), r"shape \(2, 1\) or \(2,\), got shape \(2, 2\)"),
        (np.zeros(n + 1), r"got shape \(3,\)"),
        (np.array([0.0, np.nan]), r"finite, got \[nan\] for env\(s\) \[1\]"),
        (np.array([np.inf, 0.0]), "finite"),
        (np.array([1j, 0.0]), "real numbers"),
        (["a", "b"], "real numbers"),
    ]:
        _one_line_error(ValueError, match, env.step, actions)
    _same(env.np_random_seed, ref.np_random_seed)
    for k, action in enumerate(_pushes(5, n)):  # as if the bad calls had not been made
        _same_step(env.step(action), ref.step(action), k)
    fresh = HiddenCartPoleVectorEnv(2)
    _one_line_error(ValueError, "needs a full reset", fresh.reset,
                    options={"reset_mask": np.array([True, False])})


def test_a_bad_action_does_not_move_a_scheduled_theta():
    env = _native(2, param_schedule=[(0.05, (0.4, 0.5))])
    env.reset(seed=0)
    first = env.hidden_params
    _one_line_error(ValueError, "finite", env.step, np.array([np.nan, 0.0]))
    assert env.hidden_params == first
    env.step(np.zeros(2))
    assert env.hidden_params == first  # the step at t = 0 runs with the episode's theta
    env.step(np.zeros(2))
    assert env.hidden_params == (CartPoleParams(0.4, 0.5),) * 2


def test_render_rgb_array_gives_one_frame_per_env():
    pytest.importorskip("pygame")
    env = _native(2, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.array([5.0, -5.0]))
    frames = env.render()
    assert len(frames) == 2 and all(f.shape == (400, 600, 3) and f.dtype == np.uint8 for f in frames)
    env.close()
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert _native(2).render() is None


def test_bench_vector_section_on_a_tiny_budget():
    from riskmpc.evaluation.run.bench import vector_table, vector_throughput

    figures = vector_throughput(steps=128, repeats=2, sizes=(8, 16))
    labels = ["riskmpc vector N=8", "riskmpc vector N=16", "riskmpc 8 single envs, loop",
              "riskmpc SyncVectorEnv N=8", "CartPole-v1 vector N=8"]
    assert list(figures["steps_per_s"]) == list(figures["ratios"]) == labels
    assert all(v > 0 and np.isfinite(v) for v in figures["steps_per_s"].values())
    assert figures["ratios"]["riskmpc 8 single envs, loop"] == 1.0
    table = vector_table(figures)
    assert all(label in table for label in labels) and "vs 8 singles" in table
