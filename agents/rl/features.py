"""What the RL policy sees, and the training-only reward scale.

The environment is left as it is; these wrappers sit between it and stable-baselines3.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from riskmpc import trig

if TYPE_CHECKING:
    from riskmpc.envs import HiddenCartPoleEnv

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
    sin_q, cos_q = trig.sin_cos_array(np.ascontiguousarray(q).reshape(-1))  # the same on any CPU
    return np.stack([x[..., 0], x[..., 1], sin_q.reshape(q.shape), cos_q.reshape(q.shape),
                     q - math.pi, x[..., 3]], axis=-1).astype(np.float32)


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


class TrainingCost(gym.Wrapper):
    """Training-only reward: the paper's cost with a bounded, swing-friendly angle term.

    The env's angle cost ``w_q (q - pi)^2`` (unwrapped ``q``) has two traps for SAC: on
    ``q < 0`` it is larger than hanging still, so pumping swings are punished, and past
    ``2 pi`` (an overshoot) it grows without bound, so after a first overshoot SAC
    retreats to hanging down. This wrapper charges instead, for the state before the step:

    * ``w_q (q - pi)^2`` on ``0 <= q <= 2 pi`` (the true cost, at most ``w_q pi^2``),
    * ``w_q (pi^2 - back_swing q^2)`` on ``-pi <= q < 0`` (falls on the back swing, but
      less than on the ``q > 0`` side, so ``+pi`` stays the only optimum),
    * ``w_q pi^2`` beyond (bounded),
    * plus ``violation_cost`` whenever ``|q| > pi`` (the constraint, so the upright is
      held just below ``pi``).

    Evaluation always uses the env's true cost.
    """

    def __init__(self, env: gym.Env, back_swing: float = 0.5, violation_cost: float = 10.0) -> None:
        super().__init__(env)
        if not 0.0 <= back_swing < 1.0:
            raise ValueError(f"back_swing must be in [0, 1), got {back_swing!r}")
        if not (math.isfinite(violation_cost) and violation_cost >= 0.0):
            raise ValueError(f"violation_cost must be finite and >= 0, got {violation_cost!r}")
        self.back_swing, self.violation_cost = float(back_swing), float(violation_cost)
        self.angle_weight = float(cast("HiddenCartPoleEnv", env.unwrapped).model.state_weights[2])
        self._q = 0.0

    def angle_cost(self, q: float) -> float:
        """The training angle term (with the violation cost) for pole angle ``q`` [rad]."""
        if 0.0 <= q <= 2.0 * math.pi:
            term = (q - math.pi) ** 2
        elif -math.pi <= q < 0.0:
            term = math.pi ** 2 - self.back_swing * q * q
        else:
            term = math.pi ** 2
        return self.angle_weight * term + (self.violation_cost if abs(q) > math.pi else 0.0)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._q = float(obs[2])
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        q, self._q = self._q, float(obs[2])
        true_term = self.angle_weight * (q - math.pi) ** 2
        return obs, float(reward) + true_term - self.angle_cost(q), terminated, truncated, info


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
