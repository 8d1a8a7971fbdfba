"""The Agent protocol, make_agent / list_agents, and the random agent."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import riskmpc.envs
from riskmpc.agents import (
    Agent,
    BaseAgent,
    ConfigError,
    RandomAgent,
    UnknownAgentError,
    list_agents,
    make_agent,
)
from riskmpc.agents.base import build_config
from riskmpc.envs import CartPoleModel

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)


def test_random_is_registered_through_the_entry_point_group():
    agents = list_agents()
    assert "random" in agents
    (spec,) = agents["random"]
    assert spec.distribution == "riskmpc" and spec.target.endswith(":RandomAgent")
    assert isinstance(make_agent("random", CartPoleModel()), RandomAgent)


def test_unknown_agent_lists_the_installed_ones():
    with pytest.raises(UnknownAgentError, match=r"unknown agent 'nope'.*'random'"):
        make_agent("nope", CartPoleModel())


def test_unknown_config_key_lists_the_allowed_ones():
    with pytest.raises(ConfigError, match=r"unknown config key\(s\) \['horizon'\]"):
        make_agent("random", CartPoleModel(), horizon=5)
    with pytest.raises(TypeError):  # also a TypeError, as python-control's unknown kwargs
        make_agent("random", CartPoleModel(), horizon=5)


def test_build_config_wraps_validation_errors_with_the_agent_name():
    @dataclasses.dataclass(frozen=True)
    class Config:
        horizon: int = 10

        def __post_init__(self):
            if self.horizon < 1:
                raise ValueError("horizon must be >= 1")

    assert build_config(Config, "x", {"horizon": 3}).horizon == 3
    with pytest.raises(ConfigError, match="agent 'x': horizon must be >= 1"):
        build_config(Config, "x", {"horizon": 0})


def test_agents_are_built_from_the_model_only():
    env = gym.make("riskmpc/HiddenCartPole-v0")
    with pytest.raises(TypeError, match="CartPoleModel"):
        make_agent("random", env)


def test_random_agent_is_seeded_bounded_and_follows_the_protocol():
    model = CartPoleModel()
    agent = make_agent("random", model)
    assert isinstance(agent, Agent)
    obs = np.zeros(4)

    def actions(seed):
        agent.reset(obs, seed=seed)
        return np.array([agent.act(obs) for _ in range(200)])

    a, b, c = actions(1), actions(1), actions(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.shape == (200, 1) and a.dtype == np.float32
    assert np.all(np.abs(a) <= model.force_bound) and a.std() > 4.0


def test_act_before_reset_and_bad_observations_are_refused():
    agent = make_agent("random", CartPoleModel())
    with pytest.raises(RuntimeError, match="before reset"):
        agent.act(np.zeros(4))
    with pytest.raises(ValueError, match="shape"):
        agent.reset(np.zeros(3))
    agent.reset(np.zeros(4), seed=0)
    with pytest.raises(ValueError, match="finite"):
        agent.act(np.array([0.0, np.nan, 0.0, 0.0]))


class _ConstantAgent(BaseAgent):
    name = "constant"

    @dataclasses.dataclass(frozen=True)
    class Config:
        force: float = 3.0

    def _reset(self, observation, seed):
        self.resets = getattr(self, "resets", 0) + 1

    def _act(self, observation):
        return self.config.force


def test_actions_are_clipped_to_the_force_bound():
    agent = _ConstantAgent(CartPoleModel(), force=50.0)
    agent.reset(np.zeros(4))
    np.testing.assert_array_equal(agent.act(np.zeros(4)), [10.0])


def test_sb3_evaluate_policy_drives_an_agent_unchanged():
    evaluation = pytest.importorskip("stable_baselines3.common.evaluation",
                                     reason="the rl extra is not installed")
    from stable_baselines3.common.env_util import make_vec_env

    agent = _ConstantAgent(CartPoleModel())
    venv = make_vec_env("riskmpc/HiddenCartPole-v0", n_envs=1, seed=0)
    rewards, lengths = evaluation.evaluate_policy(agent, venv, n_eval_episodes=3,
                                                  return_episode_rewards=True)
    assert lengths == [100, 100, 100] and all(r < 0 for r in rewards)
    assert agent.resets == 3  # one reset per episode, from episode_start


def test_predict_shapes_for_one_and_several_envs():
    agent = _ConstantAgent(CartPoleModel())
    action, state = agent.predict(np.zeros(4))
    assert action.shape == (1,) and state[0].tolist() == [1]  # one episode started
    action, _ = agent.predict(np.zeros((1, 4)), episode_start=np.array([True]))
    assert action.shape == (1, 1)
    action, state = agent.predict(np.zeros((3, 4)))
    assert action.shape == (3, 1) and state[0].tolist() == [0, 1, 1]  # env 0 had started
    with pytest.raises(ValueError, match="state is for 3 environments, the observation for 2"):
        agent.predict(np.zeros((2, 4)), state=state)


def test_traits_are_read_in_one_place_and_checked():
    from riskmpc.agents import AgentTraits, agent_traits, load_agent_class

    assert agent_traits(load_agent_class("oracle")) == AgentTraits(requires_true_params=True)
    assert agent_traits(RandomAgent) == AgentTraits()
    assert agent_traits(object()) == AgentTraits()  # a minimal plug-in without traits

    class Wrong:
        traits = {"requires_true_params": True}

    with pytest.raises(TypeError, match="Wrong.traits must be a riskmpc.agents.diagnostics.AgentTraits"):
        agent_traits(Wrong)
    with pytest.raises(TypeError, match="must be True or False"):
        AgentTraits(requires_true_params=1)


@pytest.mark.parametrize("name", ["nominal", "risk-averse", "oracle", "sac", "random"])
def test_shipped_agents_report_only_keys_of_the_diagnostics_schema(name):
    from riskmpc.agents import Diagnostics
    from riskmpc.evaluation.results.trajectory import SCALAR_DIAGNOSTICS, VECTOR_DIAGNOSTICS

    schema = set(Diagnostics.__annotations__)
    assert set(VECTOR_DIAGNOSTICS) | set(SCALAR_DIAGNOSTICS) <= schema  # what the harness records
    config = {"params": (0.2, 0.5)} if name == "oracle" else {}
    agent = make_agent(name, CartPoleModel(), **config)
    env = gym.make(riskmpc.envs.ENV_ID)
    obs, _ = env.reset(seed=0)
    agent.reset(obs, seed=0)
    for _ in range(2):
        obs, *_ = env.step(agent.act(obs))
        assert set(agent.diagnostics()) <= schema
