"""The env's task settings (track, force limit, parameter schedule) and their bad values;
the misspecification test on in-prior and out-of-prior data; a learner that recovers."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest

import riskmpc.envs  # noqa: F401
from riskmpc.agents import make_agent
from riskmpc.agents.estimation import MisspecificationTest
from riskmpc.agents.estimation.misspecification import threshold
from riskmpc.envs import ENV_ID, CartPoleModel
from riskmpc.evaluation.config.presets import PresetError, parse_run_config

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)


def make(**kwargs) -> gym.Env:
    return gym.make(ENV_ID, disable_env_checker=True, **kwargs)


def test_defaults_are_the_papers_task():
    env = make()
    env.reset(seed=0)
    model = env.unwrapped.model
    assert model.track_limit is None and model.force_bound == 10.0
    assert env.unwrapped.param_schedule is None and not env.unwrapped.terminate_on_track_limit
    for _ in range(30):
        _, _, terminated, _, info = env.step([10.0])
        assert info["track_violation"] is False and terminated is False


def test_track_limit_counts_violations_and_can_terminate():
    env = make(track_limit=0.3, params=(0.2, 0.5))
    env.reset(seed=0)
    flags = [env.step([10.0])[4]["track_violation"] for _ in range(20)]
    assert not flags[0] and flags[-1]  # the cart leaves the 0.3 m track under full force
    first = flags.index(True)
    env = make(track_limit=0.3, terminate_on_track_limit=True, params=(0.2, 0.5))
    env.reset(seed=0)
    for k in range(20):  # noqa: B007  (k: the step it ended at, read after the loop)
        obs, _, terminated, _, info = env.step([10.0])
        if terminated:
            break
    assert k == first and abs(obs[0]) > 0.3 and info["track_violation"]


def test_force_limit_sets_the_action_space_and_the_clipping():
    env = make(force_limit=4.0)
    assert env.action_space.high[0] == 4.0 and env.unwrapped.model.force_bound == 4.0
    env.reset(seed=0)
    info = env.step([9.0])[4]
    assert info["applied_force"] == 4.0 and info["action_clipped"]


def test_param_schedule_changes_the_hidden_theta_at_its_time():
    env = make(params=(0.2, 0.5), param_schedule=[(2.5, (0.4, 0.5))])
    env.reset(seed=1)
    seen = []
    for _ in range(60):
        seen.append(env.unwrapped.hidden_params.mass)
        env.step([0.0])
        seen[-1] = (seen[-1], env.unwrapped.hidden_params.mass)
    # the step starting at t = k dt = 2.5 s (k = 50) is the first with m = 0.4 kg
    assert [after for _, after in seen].index(0.4) == 50
    assert env.unwrapped.initial_params.mass == 0.2
    env.reset(seed=1)
    assert env.unwrapped.hidden_params.mass == 0.2  # each episode starts from its theta
    # the dynamics follow the schedule: same seed, same actions, states differ after 2.5 s
    other = make(params=(0.2, 0.5))
    other.reset(seed=1)
    a = [env.step([1.0])[0] for _ in range(55)]
    b = [other.step([1.0])[0] for _ in range(55)]
    np.testing.assert_array_equal(a[49], b[49])
    assert not np.array_equal(a[54], b[54])


def test_a_schedule_outside_the_prior_is_flagged():
    env = make(params=(0.2, 0.5), param_schedule=[(1.0, (0.8, 0.5))])
    env.reset(seed=0)
    assert env.unwrapped.params_in_prior is False
    assert make(params=(0.2, 0.5)).unwrapped is not None


@pytest.mark.parametrize("kwargs, message", [
    (dict(track_limit=0.0), "track_limit"),
    (dict(track_limit=float("inf")), "track_limit"),
    (dict(track_limit="far"), "track_limit"),
    (dict(force_limit=-1.0), "force_limit"),
    (dict(force_limit=True), "force_limit"),
    (dict(terminate_on_track_limit=True), "needs a track_limit"),
    (dict(terminate_on_track_limit="yes", track_limit=1.0), "True or False"),
    (dict(param_schedule=[(0.0, (0.3, 0.5))]), "time must be"),
    (dict(param_schedule=[(2.0, (0.3, 0.5)), (1.0, (0.3, 0.5))]), "increase strictly"),
    (dict(param_schedule=[(1.0, (-0.3, 0.5))]), "mass"),
    (dict(param_schedule=[(1.0, 0.3)]), "param_schedule\\[0\\]"),
    (dict(param_schedule=[]), "empty"),
    (dict(param_schedule="payload"), "list of"),
    (dict(model=CartPoleModel(), track_limit=1.0), "either model"),
])
def test_bad_task_settings_are_refused_with_their_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make(**kwargs)


def test_bad_actions_and_seeds_are_refused():
    env = make()
    env.reset(seed=0)
    for action in (1 + 2j, np.array([1 + 0j])):
        with pytest.raises(ValueError, match="action must be"):
            env.step(action)
    for seed in (1.7, "3", True):
        with pytest.raises(ValueError, match="seed must be an integer"):
            env.reset(seed=seed)


def test_the_model_carries_the_limits_never_theta_or_the_schedule():
    env = make(track_limit=0.5, force_limit=8.0, params=(0.3, 0.7),
               param_schedule=[(1.0, (0.4, 0.6))])
    model = env.unwrapped.model
    names = {f.name for f in dataclasses.fields(model)}
    assert model.track_limit == 0.5 and model.force_bound == 8.0
    assert not names & {"mass", "length", "params", "theta", "param_schedule", "schedule"}
    assert model == CartPoleModel(track_limit=0.5, force_bound=8.0)  # nothing hidden in it
    env.reset(seed=0)
    info = env.step([0.0])[4]
    assert all(not isinstance(v, (tuple, list)) for v in info.values())


def test_presets_take_the_task_settings_and_check_them():
    raw = {"agents": ["nominal"], "env": {"track_limit": 0.5, "force_limit": 8.0,
                                          "terminate_on_track_limit": True,
                                          "param_schedule": [[2.5, [0.4, 0.5]]]}}
    config, _ = parse_run_config("t", raw)
    assert config.env.model().track_limit == 0.5 and config.env.model().force_bound == 8.0
    assert config.env.param_schedule == ((2.5, (0.4, 0.5)),)
    for env, message in [({"track_limit": -1}, "track_limit"),
                         ({"force_limit": "10"}, "force_limit"),
                         ({"terminate_on_track_limit": True}, "needs a track_limit"),
                         ({"terminate_on_track_limit": 1, "track_limit": 1.0}, "true or false"),
                         ({"param_schedule": [[2.5, [0.4]]]}, "param_schedule")]:
        with pytest.raises(PresetError, match=message):
            parse_run_config("t", {"agents": ["nominal"], "env": env})


def test_a_recorded_episode_follows_the_schedule_and_so_do_its_errors(tmp_path):
    from riskmpc.evaluation.analysis.metrics import estimation_errors
    from riskmpc.evaluation.results.trajectory import Trajectory
    from riskmpc.evaluation.run.episode import run_task, tasks_for

    raw = {"agents": ["nominal"], "episodes": 1, "max_steps": 20,
           "env": {"params": [0.2, 0.5], "param_schedule": [[0.5, [0.4, 0.6]]]}}
    config, _ = parse_run_config("t", raw)
    outcome = run_task(tasks_for(config, [("nominal", 0)])[0])
    np.savez(tmp_path / "t.npz", **outcome.trajectory.to_arrays())
    with np.load(tmp_path / "t.npz") as npz:  # as stored and read back
        traj = Trajectory.from_arrays(npz)
    # steps 0-9 (t < 0.5 s) at the start's theta, steps 10-19 at the schedule's
    np.testing.assert_array_equal(traj.theta_path[:10], np.tile([0.2, 0.5], (10, 1)))
    np.testing.assert_array_equal(traj.theta_path[10:], np.tile([0.4, 0.6], (10, 1)))
    np.testing.assert_array_equal(traj.theta_final, [0.4, 0.6])
    np.testing.assert_allclose(estimation_errors(traj),
                               np.linalg.norm(traj.estimate - traj.theta_path, axis=-1))
    # the last error is the final metric's, against the theta at the end
    assert estimation_errors(traj)[-1] == pytest.approx(outcome.record["metrics"]["estimation_error"])


def test_coverage_and_the_crlb_of_a_scheduled_episode_use_each_step_s_theta():
    """ambiguity_coverage asks for the theta in force at each step; the Fisher information
    takes each transition at the theta it was simulated with."""
    from riskmpc.agents.estimation import FisherInformation
    from riskmpc.evaluation.analysis.metrics import episode_metrics
    from riskmpc.evaluation.run.episode import run_task, tasks_for

    raw = {"agents": ["nominal"], "episodes": 1, "max_steps": 20,
           "env": {"params": [0.2, 0.5], "param_schedule": [[0.5, [0.4, 0.6]]]}}
    config, _ = parse_run_config("t", raw)
    traj = run_task(tasks_for(config, [("nominal", 0)])[0]).trajectory
    model = CartPoleModel()
    # a box around the start's theta for the first 10 steps, then around the new one
    following = dataclasses.replace(traj, ambiguity_low=traj.theta_path - 0.01,
                                    ambiguity_high=traj.theta_path + 0.01)
    assert episode_metrics(following, model.dt, model)["ambiguity_coverage"] == 1.0
    start_only = np.tile([0.2, 0.5], (20, 1))
    stuck = dataclasses.replace(traj, ambiguity_low=start_only - 0.01,
                                ambiguity_high=start_only + 0.01)
    assert episode_metrics(stuck, model.dt, model)["ambiguity_coverage"] == 0.0
    info = FisherInformation(model)
    info.update(traj.states[:10], traj.actions[:10], [0.2, 0.5])
    info.update(traj.states[10:-1], traj.actions[10:], [0.4, 0.6])
    assert episode_metrics(traj, model.dt, model)["crlb_least"] == pytest.approx(info.crlb_std[0])


# --- the misspecification test -----------------------------------------------------------
def random_forcing(theta, seed, steps=60):
    """Transitions of the env at ``theta`` under uniformly random forces."""
    env = make(params=theta)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    test = MisspecificationTest(env.unwrapped.model, alpha=0.01)
    for _ in range(steps):
        u = float(np.float32(rng.uniform(-10, 10)))
        nxt = env.step([u])[0]
        test.add(obs, u, nxt)
        obs = nxt
    return test, env.unwrapped.model


def test_the_statistic_at_the_truth_is_chi_square_and_the_threshold_its_tail():
    test, _ = random_forcing((0.2, 0.5), seed=3, steps=100)
    ssr = float(test.ssr([0.2, 0.5]))
    assert abs(ssr - 400) < 5 * math.sqrt(800)  # chi^2(400): mean 400, sd 28
    assert threshold(100, 0.01) > 400 + 4 * math.sqrt(800)
    from scipy import stats

    for n in (1, 7, 100, 2000):  # the union bound's quantile, to the last bit
        assert threshold(n, 0.01) == stats.chi2.isf(0.01 / (n * (n + 1)), 4 * n)


# two in the default suite (a draw from the prior and a corner), the rest with -m slow
@pytest.mark.parametrize("seed", [0, 4, *(pytest.param(s, marks=pytest.mark.slow)
                                      for s in (1, 2, 3, 5))])
def test_detection_stays_quiet_in_the_prior_at_every_step(seed):
    rng = np.random.default_rng(100 + seed)
    model = CartPoleModel()
    theta = model.sample_prior(rng) if seed < 4 else (model.prior_low, model.prior_high)[seed - 4]
    env = make(params=tuple(theta))
    obs, _ = env.reset(seed=seed)
    test = MisspecificationTest(model)
    for _ in range(60):
        u = float(np.float32(rng.uniform(-10, 10)))
        nxt = env.step([u])[0]
        test.add(obs, u, nxt)
        obs = nxt
        fit, _ = test.fit(model.prior_low, model.prior_high)
        assert not test.rejects(fit, model.prior_low, model.prior_high)


@pytest.mark.parametrize("theta", [(0.6, 0.2), (0.2, 0.12), (0.2, 1.4)])
def test_detection_fires_outside_the_prior_and_the_fit_finds_the_truth(theta):
    test, model = random_forcing(theta, seed=0, steps=20)
    low, high = model.prior_low, model.prior_high
    assert test.rejects(np.clip(theta, low, high), low, high)
    _, value = test.fit(low / 10, high * 10)
    assert value <= float(test.ssr(theta)) + 1e-6  # at least as good as the truth
    assert value <= threshold(test.n, test.alpha)
    box = test.consistent_box(low / 10, high * 10)
    assert np.all(box[0] <= theta) and np.all(theta <= box[1])


def test_a_parameter_change_is_detected_and_forgetting_explains_the_rest():
    env = make(params=(0.2, 0.5), param_schedule=[(1.0, (0.45, 0.3))])
    obs, _ = env.reset(seed=0)
    model, rng = env.unwrapped.model, np.random.default_rng(0)
    test = MisspecificationTest(model)
    fired = None
    for k in range(60):
        u = float(np.float32(rng.uniform(-10, 10)))
        nxt = env.step([u])[0]
        test.add(obs, u, nxt)
        obs = nxt
        if fired is None and test.rejects(test.fit(model.prior_low, model.prior_high)[0],
                                          model.prior_low, model.prior_high):
            fired = k
    assert fired is not None and 20 <= fired < 40  # after the change at step 20
    test.reset(test.transitions[-20:])
    assert not test.rejects(test.fit(model.prior_low, model.prior_high)[0], model.prior_low,
                            model.prior_high)


@pytest.mark.parametrize("new, seed", [pytest.param((0.45, 0.3), 0, marks=pytest.mark.slow),
                                       pytest.param((0.4, 0.5), 1, marks=pytest.mark.slow),
                                       ((0.4, 0.5), 2)])
def test_the_change_point_is_found_where_the_schedule_put_it(new, seed):
    """At detection, the most likely split of the stored transitions is the schedule's:
    the learner keeps only the new theta's transitions (none from before the change)."""
    env = make(params=(0.2, 0.5), param_schedule=[(1.0, new)])
    obs, _ = env.reset(seed=seed)
    model, rng = env.unwrapped.model, np.random.default_rng(seed)
    test = MisspecificationTest(model)
    low, high = model.prior_low / 3, model.prior_high * 3
    for k in range(60):  # noqa: B007  (k: the step it fired at, read after the loop)
        u = float(np.float32(rng.uniform(-10, 10)))
        nxt = env.step([u])[0]
        test.add(obs, u, nxt)
        obs = nxt
        if test.rejects(test.fit(low, high)[0], low, high):
            break
    assert 20 <= k < 40, k  # detected after the change at step 20
    assert test.change_point(low, high, window=20) == test.n - 20  # the transitions since
    assert test.change_point(low, high, window=3) <= 3


@pytest.mark.parametrize("episode", [0, 1])
def test_after_a_pickup_the_risk_averse_set_holds_the_new_theta_to_the_end(episode):
    """The payload preset's pickup (0.2 -> 0.4 kg at 0.5 s, mid swing-up): A_k holds the
    theta in force at every step but the first one or two after the change (before the
    test can tell), then to the end of the episode."""
    from riskmpc.evaluation.run.episode import run_task, tasks_for

    raw = {"agents": ["risk-averse"], "episodes": 2, "max_steps": 60,
           "env": {"params": [0.2, 0.5], "param_schedule": [[0.5, [0.4, 0.5]]]}}
    config, _ = parse_run_config("t", raw)
    traj = run_task(tasks_for(config, [("risk-averse", episode)])[0]).trajectory
    inside = np.all((traj.ambiguity_low <= traj.theta_path)
                    & (traj.theta_path <= traj.ambiguity_high), axis=1)
    assert inside[:10].all() and inside[12:].all(), np.flatnonzero(~inside)


@pytest.mark.parametrize("name", ["nominal", "risk-averse",
                                  *(pytest.param(n, marks=pytest.mark.slow) for n in ("stochastic", "cvar"))])
def test_a_learner_recovers_outside_the_prior_and_balances(name):
    from riskmpc.evaluation.config.seeding import episode_seeds

    settled = 0
    for episode in (0, 1, 2):  # the outside preset's first episodes (8 s, as the preset)
        seeds = episode_seeds(0, episode)
        env = make(params=(0.6, 0.2), max_episode_steps=160)
        obs, _ = env.reset(seed=seeds.env)
        agent = make_agent(name, env.unwrapped.model)
        agent.reset(obs, seed=seeds.agent)
        angles = []
        for _ in range(160):
            obs = env.step(agent.act(obs))[0]
            angles.append(obs[2])
        d = agent.diagnostics()
        assert d["misspecified"] and d["misspecification_step"] <= 5 and d["recoveries"] >= 1
        assert d["support_high"][0] > 0.6 and d["support_low"][1] < 0.2  # widened to the truth
        np.testing.assert_allclose(d["estimate"], [0.6, 0.2], rtol=0.05)
        settled += bool(np.all(np.abs(np.array(angles[-20:]) - math.pi) < 0.2))
    assert settled >= 2


def test_detection_off_and_detect_only():
    env = make(params=(0.6, 0.2))
    obs, _ = env.reset(seed=1)
    for mode, recovers in (("detect", 0), ("off", None)):
        agent = make_agent("nominal", env.unwrapped.model, misspecification=mode)
        agent.reset(obs, seed=1)
        x = obs
        for _ in range(5):
            x = env.step(agent.act(x))[0]
        d = agent.diagnostics()
        assert d.get("recoveries") == recovers
        assert d.get("misspecified", False) is (mode == "detect")


def test_the_lazy_lqr_table_matches_the_exact_riccati_solution_anywhere():
    from riskmpc.agents.mpc.lqr import LazyLqrTable, discrete_lqr_batch

    model = CartPoleModel()
    table = LazyLqrTable(model)
    thetas = np.array([[0.6, 0.2], [0.02, 0.12], [2.5, 0.9], [0.2, 0.5]])  # in and far outside the prior
    p, k = table.lookup(thetas)
    p_exact, k_exact = discrete_lqr_batch(model, thetas)
    for s in range(len(thetas)):
        assert np.max(np.abs(p[s] - p_exact[s])) <= 1e-3 * np.max(np.abs(p_exact[s]))
        assert np.max(np.abs(k[s] - k_exact[s])) <= 1e-3 * np.max(np.abs(k_exact[s]))
    solved = len(table._nodes)
    again, _ = table.lookup(thetas[::-1])  # the same cells: nothing new to solve
    assert len(table._nodes) == solved and np.allclose(again[::-1], p)


def test_the_oracle_knows_the_schedule():
    schedule = [(1.0, (0.4, 0.5))]
    env = make(params=(0.2, 0.5), param_schedule=schedule)
    obs, _ = env.reset(seed=0)
    agent = make_agent("oracle", env.unwrapped.model, params=(0.2, 0.5), param_schedule=schedule,
                       selection_steps=5)
    agent.reset(obs, seed=0)
    seen = []
    for _ in range(30):
        obs = env.step(agent.act(obs))[0]
        seen.append(agent.diagnostics()["estimate"][0])
    assert seen[18] == 0.2 and seen[20] == 0.4  # acts on 0.4 kg from the step at t = 1 s
