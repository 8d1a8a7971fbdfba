"""The one episode loop (:mod:`riskmpc.evaluation.run.rollout`): what observers see, and that
the harness, ``riskmpc bench``, the policy evaluation and the benchmark scripts all run
their episodes through it."""

from __future__ import annotations

import ast
import itertools
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import riskmpc.envs
from riskmpc.agents import make_agent
from riskmpc.evaluation.config.presets import load_run_config
from riskmpc.evaluation.run.bench import timed_episode
from riskmpc.evaluation.run.episode import build_task_agent, run_task, start_episode, tasks_for
from riskmpc.evaluation.run.policy_episodes import evaluate_episodes
from riskmpc.evaluation.run.rollout import PolicyAgent, Transitions, run_episode

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

ROOT = Path(__file__).resolve().parents[1]


def test_observers_see_every_step_in_order_and_the_loop_stops_at_the_time_limit():
    env = gym.make(riskmpc.envs.ENV_ID, max_episode_steps=30)
    obs, _ = env.reset(seed=3)
    seen, transitions = [], Transitions()
    n = run_episode(env, make_agent("random", riskmpc.envs.CartPoleModel()), obs, seed=1,
                    observers=[seen.append, transitions])
    assert n == 30 and [s.index for s in seen] == list(range(30))
    assert seen[-1].truncated and not any(s.truncated for s in seen[:-1])
    np.testing.assert_array_equal(seen[0].observation, obs)
    for a, b in itertools.pairwise(seen):
        np.testing.assert_array_equal(a.next_observation, b.observation)
    assert all(s.act_time >= 0 and s.env_time >= 0 and np.isnan(s.act_cpu_time) for s in seen)
    assert [u for _, u, _ in transitions.steps] == [s.info["applied_force"] for s in seen]


def test_policy_agent_resets_with_the_seed_and_acts_on_the_state():
    calls = []
    agent = PolicyAgent(lambda x: np.array([20.0]), reset=lambda x, seed: calls.append(seed))
    env = gym.make(riskmpc.envs.ENV_ID, max_episode_steps=3)
    obs, _ = env.reset(seed=0)
    transitions = Transitions()
    run_episode(env, agent, obs, seed=7, observers=[transitions])
    assert calls == [7] and agent.diagnostics() == {}
    assert [u for _, u, _ in transitions.steps] == [10.0] * 3  # clipped by the env: as applied


def test_harness_bench_and_a_manual_run_drive_the_same_episode():
    config, _ = load_run_config("default", episodes=1)
    task = tasks_for(config, [("random", 0)])[0]
    traj = run_task(task).trajectory
    env, obs, theta, seeds = start_episode(task)
    transitions = Transitions()
    run_episode(env, build_task_agent(task, env.unwrapped.model, theta), obs, seed=seeds.agent,
                observers=[transitions])
    np.testing.assert_array_equal(traj.actions, [u for _, u, _ in transitions.steps])
    np.testing.assert_array_equal(traj.states[1:], [y for _, _, y in transitions.steps])
    assert timed_episode(task).shape == (len(traj.actions), 2)


def test_policy_episodes_score_what_the_loop_ran():
    m = evaluate_episodes(lambda x: np.zeros(1), seeds=[0, 1])
    assert m["total_cost"].shape == (2,) and np.all(m["total_cost"] > 0)
    assert np.all(m["success"] == 0.0)  # u = 0 never swings the pole up


def _calls(tree: ast.AST) -> set[str]:
    return {node.func.attr for node in ast.walk(tree)
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)}


def test_only_the_rollout_module_drives_an_agent_and_an_env_together():
    """One episode loop: no module of the harness or script of ``benchmarks/`` calls both
    ``.act(`` and ``env.step(`` itself (the loop is ``run_episode``)."""
    files = [*(ROOT / "evaluation").glob("*.py"), *(ROOT / "benchmarks").glob("*.py")]
    offenders = [f.relative_to(ROOT).as_posix() for f in files
                 if f.name != "rollout.py" and {"act", "step"} <= _calls(ast.parse(f.read_text()))]
    assert offenders == []
