"""The plant: the paper's cart-pole with hidden pole mass and length.

Importing this package registers ``riskmpc/HiddenCartPole-v0`` with Gymnasium::

    import gymnasium as gym
    import riskmpc.envs
    env = gym.make("riskmpc/HiddenCartPole-v0")
"""

from gymnasium.envs.registration import register, registry

from riskmpc.envs.cartpole import HiddenCartPoleEnv
from riskmpc.envs.dynamics import (derivatives, mechanical_energy, rk4_step, rk4_step_scalar,
                                   upright_linearization)
from riskmpc.envs.model import CartPoleModel, CartPoleParams

ENV_ID = "riskmpc/HiddenCartPole-v0"
MAX_EPISODE_STEPS = 100

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="riskmpc.envs.cartpole:HiddenCartPoleEnv",
             max_episode_steps=MAX_EPISODE_STEPS)

__all__ = ["ENV_ID", "MAX_EPISODE_STEPS", "CartPoleModel", "CartPoleParams", "HiddenCartPoleEnv",
           "derivatives", "mechanical_energy", "rk4_step", "rk4_step_scalar",
           "upright_linearization"]
