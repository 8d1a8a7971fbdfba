"""What the RL policy sees, and the training-only reward scale.

The environment is left as it is; these wrappers sit between it and stable-baselines3.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

FEATURE_NAMES: tuple[str, ...] = ("p", "p_dot", "sin_q", "cos_q", "q_minus_pi", "q_dot")
FEATURE_DIM = len(FEATURE_NAMES)


def policy_features(x: ArrayLike) -> NDArray[np.float32]:
    """Policy input from the state.

    Args:
        x: state ``(..., 4)`` [m, m/s, rad, rad/s], ``q`` unwrapped.

    Returns:
        ``(..., 6)`` float32: ``[p, p_dot, sin q, cos q, q - pi, q_dot]``. ``sin``/``cos``
        give the pole's direction smoothly; the unwrapped ``q - pi`` is kept because the
        angle constraint ``|q| <= pi`` and the cost depend on the full turn count.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-1:] != (4,):
        raise ValueError(f"x must have shape (..., 4), got {x.shape}")
    q = x[..., 2]
    return np.stack([x[..., 0], x[..., 1], np.sin(q), np.cos(q), q - math.pi, x[..., 3]],
                    axis=-1).astype(np.float32)


def feature_space() -> spaces.Box:
    """The ``Box(-inf, inf, (6,), float32)`` of :func:`policy_features`."""
    return spaces.Box(-np.inf, np.inf, shape=(FEATURE_DIM,), dtype=np.float32)


class PolicyFeatures(gym.ObservationWrapper):
    """Observation wrapper: the env's state ``(4,)`` becomes :func:`policy_features` ``(6,)``."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        if env.observation_space.shape != (4,):
            raise ValueError(f"PolicyFeatures wraps the cart-pole's (4,) state, got an "
                             f"observation space of shape {env.observation_space.shape}")
        self.observation_space = feature_space()

    def observation(self, observation: NDArray[np.float64]) -> NDArray[np.float32]:
        return policy_features(observation)


class BackSwingShaping(gym.Wrapper):
    """Training-only reward: the paper's cost with the back-swing side softened.

    The env's angle cost ``w_q (q - pi)^2`` (unwrapped ``q``) is larger on ``q < 0`` than
    hanging still, so any pumping swing is punished and SAC stays hanging down. On
    ``-pi <= q < 0`` this wrapper charges ``w_q (pi^2 - back_swing * q^2)`` instead: it
    falls as the pole swings back, but less than the true cost on the ``q > 0`` side, so
    the upright at ``+pi`` stays the only optimum; beyond ``-pi`` the true cost (a jump
    of ``>= 3 w_q pi^2``) acts as the constraint penalty. The reward of step k is the
    cost of the state before the step, as in the env. Evaluation uses the true cost.
    """

    def __init__(self, env: gym.Env, back_swing: float = 0.5) -> None:
        super().__init__(env)
        if not 0.0 <= back_swing < 1.0:
            raise ValueError(f"back_swing must be in [0, 1), got {back_swing!r}")
        self.back_swing = float(back_swing)
        self.angle_weight = float(env.unwrapped.model.state_weights[2])
        self._q = 0.0

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._q = float(obs[2])
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        q, self._q = self._q, float(obs[2])
        if -math.pi <= q < 0.0:
            true_term = (q - math.pi) ** 2
            soft_term = math.pi ** 2 - self.back_swing * q * q
            reward = float(reward) + self.angle_weight * (true_term - soft_term)
        return obs, reward, terminated, truncated, info


class RewardScale(gym.RewardWrapper):
    """Multiplies the reward by ``scale`` (training only: the env's reward is -stage cost,
    about -100 per step hanging down, too large for SAC's critics). Evaluation always
    reports the unscaled cost from ``info["stage_cost"]``."""

    def __init__(self, env: gym.Env, scale: float) -> None:
        super().__init__(env)
        if not (math.isfinite(scale) and scale > 0.0):
            raise ValueError(f"reward scale must be a finite positive number, got {scale!r}")
        self.scale = float(scale)

    def reward(self, reward: Any) -> float:
        return self.scale * float(reward)
