"""SB3's ``predict`` on our agents: reproducible, one agent state per env of a VecEnv, and
``stable_baselines3.common.evaluation.evaluate_policy`` gives the same numbers twice."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import riskmpc.envs
from riskmpc.agents import BaseAgent, make_agent
from riskmpc.agents.base import predict_seed
from riskmpc.envs import CartPoleModel

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

MODEL = CartPoleModel()


class _Recorder(BaseAgent):
    """Pushes with a force drawn at reset (so the seed shows in the actions); records
    its resets."""

    name = "recorder"

    @dataclasses.dataclass(frozen=True)
    class Config:
        scale: float = 1.0

    def _reset(self, observation, seed):
        self.seeds = [*getattr(self, "seeds", []), seed]
        self.force = self.config.scale * np.random.default_rng(seed).uniform(-5, 5)

    def _act(self, observation):
        return self.force


def test_each_env_has_its_own_agent_reset_only_at_its_episode_start():
    agent = _Recorder(MODEL, scale=2.0)
    obs = np.zeros((3, 4))
    actions, state = agent.predict(obs, episode_start=np.ones(3, dtype=bool))
    assert actions.shape == (3, 1) and actions.dtype == np.float32
    copies = agent._env_agents(3)
    assert copies[0] is agent and all(c.config.scale == 2.0 for c in copies)
    assert len({float(a) for a in actions[:, 0]}) == 3  # three seeds, three forces
    again, state = agent.predict(obs, state=state, episode_start=np.array([False, True, False]))
    assert [len(c.seeds) for c in copies] == [1, 2, 1]  # only env 1 was reset
    assert again[0] == actions[0] and again[2] == actions[2] and again[1] != actions[1]
    assert copies[1].seeds == [predict_seed(0, 1, 0), predict_seed(0, 1, 1)]
    assert state[0].tolist() == [1, 2, 1]


def test_a_rollout_restarts_its_seeds_and_the_root_seed_changes_them():
    agent = _Recorder(MODEL)
    first, _ = agent.predict(np.zeros((2, 4)), episode_start=np.ones(2, dtype=bool))
    again, _ = agent.predict(np.zeros((2, 4)), episode_start=np.ones(2, dtype=bool))
    np.testing.assert_array_equal(first, again)  # state=None: a new rollout, same seeds
    agent.predict_root_seed = 7
    other, _ = agent.predict(np.zeros((2, 4)), episode_start=np.ones(2, dtype=bool))
    assert not np.array_equal(first, other)


@pytest.mark.parametrize("name", ["sac", "nominal"])
@pytest.mark.parametrize("n_envs", [1, 4])
def test_evaluate_policy_twice_gives_identical_numbers(name, n_envs):
    evaluation = pytest.importorskip("stable_baselines3.common.evaluation",
                                     reason="the rl extra is not installed")
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    agent = make_agent(name, MODEL)  # one agent object for both runs, as a user would
    runs = []
    for _ in range(2):
        venv = DummyVecEnv([lambda: Monitor(gym.make(riskmpc.envs.ENV_ID))] * n_envs)
        venv.seed(3)
        runs.append(evaluation.evaluate_policy(agent, venv, n_eval_episodes=4,
                                               return_episode_rewards=True))
    assert runs[0] == runs[1]
    rewards, lengths = runs[0]
    assert lengths == [100] * 4 and len(set(rewards)) == 4  # four distinct episodes
