"""The plant: the paper's cart-pole with hidden pole mass and length.

Importing this package registers ``riskmpc/HiddenCartPole-v0`` with Gymnasium::

    import gymnasium as gym
    import riskmpc.envs
    env = gym.make("riskmpc/HiddenCartPole-v0")
    envs = gym.make_vec("riskmpc/HiddenCartPole-v0", num_envs=8,
                        vectorization_mode="vector_entry_point")  # HiddenCartPoleVectorEnv
"""

from gymnasium.envs.registration import register, registry

from riskmpc.envs.cartpole import HiddenCartPoleEnv
from riskmpc.envs.dynamics import (
    derivatives,
    mechanical_energy,
    rk4_step,
    rk4_step_scalar,
    upright_linearization,
)
from riskmpc.envs.model import CartPoleModel, CartPoleParams

ENV_ID = "riskmpc/HiddenCartPole-v0"
MAX_EPISODE_STEPS = 100

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="riskmpc.envs.cartpole:HiddenCartPoleEnv",
             vector_entry_point="riskmpc.envs.vector:HiddenCartPoleVectorEnv",
             max_episode_steps=MAX_EPISODE_STEPS)


def __getattr__(name: str):
    if name == "HiddenCartPoleVectorEnv":  # imported when first asked for: it compiles with numba
        from riskmpc.envs.vector import HiddenCartPoleVectorEnv

        return HiddenCartPoleVectorEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["ENV_ID", "MAX_EPISODE_STEPS", "CartPoleModel", "CartPoleParams", "HiddenCartPoleEnv",
           "HiddenCartPoleVectorEnv",
           "derivatives", "mechanical_energy", "rk4_step", "rk4_step_scalar",
           "upright_linearization"]
