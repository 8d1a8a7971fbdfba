"""The hidden-parameter cart-pole environment, ``riskmpc/HiddenCartPole-v0``."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from riskmpc.envs.dynamics import rk4_step_scalar
from riskmpc.envs.model import CartPoleModel, CartPoleParams


class HiddenCartPoleEnv(gym.Env[NDArray[np.float64], NDArray[np.float32]]):
    """Swing up and balance a cart-pole whose pole mass and length are hidden.

    ## Description

    The cart-pole of Section 7 of "Bayesian risk-averse MPC": a cart of known mass
    M = 1.0 kg on a frictionless track carries a pole, modelled as a point mass m at the
    end of a massless rod of length l. Both m and l are *hidden*: they are drawn from a
    prior at every reset and never shown to the agent, which must learn them from the
    trajectory. The pole starts hanging down; the task is to swing it up, hold it upright
    and keep the angle within ``|q| <= pi``. The continuous-time equations are integrated
    with RK4 (dt = 0.05 s, force held constant over a step), after which Gaussian process
    noise ``w ~ N(0, sigma_w^2 I_4)``, sigma_w = 0.01, is added to the state.

    ## Action Space

    ``Box(-10, 10, (1,), float32)``: the horizontal force u [N] on the cart. Actions
    outside the bounds are clipped (actuator saturation) and ``info["action_clipped"]`` is
    True. NaN/inf or wrongly shaped actions raise ``ValueError`` and leave the state as it
    was. Shapes ``(1,)`` and ``()`` are accepted.

    ## Observation Space

    ``Box(-F, F, (4,), float64)`` with ``F`` the largest float64 (the state is unbounded),
    the full state, with no observation noise:

    | Num | Observation         | Unit  | Min  | Max |
    |-----|---------------------|-------|------|-----|
    | 0   | cart position p     | m     | -F   | F   |
    | 1   | cart velocity p_dot | m/s   | -F   | F   |
    | 2   | pole angle q        | rad   | -F   | F   |
    | 3   | pole rate q_dot     | rad/s | -F   | F   |

    ``q = 0`` is hanging down and ``q = pi`` upright; ``q`` is *not* wrapped, so a full
    turn shows as ``|q| > pi``.

    ## Hidden parameters

    | Parameter | Symbol | Unit | Prior (default)        | Reached through                  |
    |-----------|--------|------|------------------------|----------------------------------|
    | pole mass | m      | kg   | uniform on [0.05, 0.5] | ``env.unwrapped.hidden_params``  |
    | pole length | l    | m    | uniform on [0.25, 1.0] | ``env.unwrapped.hidden_params``  |

    The prior box is the controllers' belief and is public in ``env.unwrapped.model``
    (a :class:`~riskmpc.envs.CartPoleModel`). The true values are never in the
    observation or in ``info``; ``env.unwrapped.hidden_params`` (a
    :class:`~riskmpc.envs.CartPoleParams`) is there for evaluation harnesses and oracle
    agents only.

    ## Rewards

    ``reward = -c(x_k, u_k)``, the paper's stage cost of the state *before* the step and
    the applied (clipped) force: ``c(x, u) = (x - x*)^T Q (x - x*) + R u^2`` with
    ``Q = diag(1, 0.1, 10, 0.1)``, ``R = 0.01``, ``x* = [0, 0, pi, 0]``. The stage cost is
    also in ``info["stage_cost"]``.

    ## Starting State

    ``x0 = [0, 0, 0, 0]`` (hanging down at rest) unless ``reset(options={"initial_state":
    x0})`` gives one. ``theta`` is drawn uniformly from the prior box with
    ``self.np_random`` unless the constructor's ``params`` or ``reset(options={"params":
    (m, l)})`` fix it. Fixed parameters outside the prior support are allowed (for
    out-of-prior studies) and flagged by ``env.unwrapped.params_in_prior``.

    ## Episode End

    Never terminates; truncated after 100 steps by the registration's ``TimeLimit``.

    ## Info

    ``stage_cost`` (float), ``constraint_violation`` (bool, ``|q| > pi`` for the new state),
    ``action_clipped`` (bool), ``applied_force`` (float, N).

    ## Arguments

    | Argument       | Default        | Meaning                                           |
    |----------------|----------------|---------------------------------------------------|
    | render_mode    | None           | "rgb_array" or "human" (pygame, extra ``render``) |
    | mass_bounds    | (0.05, 0.5)    | prior support of m [kg]                           |
    | length_bounds  | (0.25, 1.0)    | prior support of l [m]                            |
    | noise_std      | 0.01           | sigma_w of the process noise                      |
    | params         | None           | fix theta = (m, l) for every reset                |
    | model          | None           | a whole :class:`CartPoleModel` (excludes the above three model kwargs) |

    ```python
    import gymnasium as gym
    import riskmpc.envs
    env = gym.make("riskmpc/HiddenCartPole-v0", params=(0.2, 0.5))
    ```

    ## Version History

    * v0: initial version, the paper's settings.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20}

    def __init__(self, render_mode: str | None = None, *,
                 mass_bounds: tuple[float, float] | None = None,
                 length_bounds: tuple[float, float] | None = None,
                 noise_std: float | None = None,
                 params: tuple[float, float] | CartPoleParams | None = None,
                 model: CartPoleModel | None = None) -> None:
        overrides = {k: v for k, v in (("mass_bounds", mass_bounds),
                                       ("length_bounds", length_bounds),
                                       ("noise_std", noise_std)) if v is not None}
        if model is not None and overrides:
            raise ValueError(f"give either model or {sorted(overrides)}, not both")
        self.model: CartPoleModel = model if model is not None else CartPoleModel(**overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} "
                             f"or None, got {render_mode!r}")
        self.render_mode = render_mode
        self._fixed_params = None if params is None else _as_params(params, "params")
        bound = np.float32(self.model.force_bound)
        self.action_space = spaces.Box(-bound, bound, shape=(1,), dtype=np.float32)
        big = np.finfo(np.float64).max  # unbounded state; finite bounds keep the checkers quiet
        self.observation_space = spaces.Box(-big, big, shape=(4,), dtype=np.float64)
        self._state: tuple[float, float, float, float] | None = None
        self._params: CartPoleParams | None = None
        self._renderer = None

    # --- ground truth, for harnesses and oracles only --------------------------------
    @property
    def hidden_params(self) -> CartPoleParams:
        """The true ``theta = (m, l)`` of the current episode (evaluation only)."""
        if self._params is None:
            raise RuntimeError("hidden_params is set by reset(); call env.reset() first")
        return self._params

    @property
    def params_in_prior(self) -> bool:
        """Whether the current true theta lies inside the model's prior support."""
        return bool(self.model.in_support(self.hidden_params.as_array()))

    # --- Gymnasium API ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Start an episode; ``options`` may hold ``params`` (m, l) and ``initial_state`` (4,)."""
        if seed is not None:
            seed = int(seed)
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"params", "initial_state"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; "
                             "allowed: 'params', 'initial_state'")
        if options.get("params") is not None:
            params = _as_params(options["params"], "options['params']")
        elif self._fixed_params is not None:
            params = self._fixed_params
        else:
            m, l = self.model.sample_prior(self.np_random)
            params = CartPoleParams(float(m), float(l))
        x0 = options.get("initial_state")
        if x0 is None:
            state = (0.0, 0.0, 0.0, 0.0)
        else:
            arr = np.asarray(x0, dtype=float)
            if arr.shape != (4,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"options['initial_state'] must be 4 finite numbers, got {x0!r}")
            state = tuple(float(v) for v in arr)
        self._params, self._state = params, state
        if self.render_mode == "human":
            self.render()
        return np.array(state), {}

    def step(self, action: Any) -> tuple[NDArray[np.float64], float, bool, bool, dict[str, Any]]:
        """Apply force ``action`` [N] for dt; returns ``(obs, reward, terminated, truncated, info)``."""
        if self._state is None:
            raise RuntimeError("step() called before reset(): call env.reset() first")
        u_raw = _as_force(action)
        bound = self.model.force_bound
        u = min(max(u_raw, -bound), bound)
        m, l = self._params.mass, self._params.length
        model = self.model
        cost = model.stage_cost_scalar(self._state, u)
        nxt = rk4_step_scalar(self._state, u, m, l, model.dt, model.cart_mass, model.gravity)
        if model.noise_std > 0.0:
            nxt = np.add(nxt, model.noise_std * self.np_random.standard_normal(4))
        obs = np.array(nxt, dtype=np.float64)
        if not np.all(np.isfinite(obs)):  # cannot happen for bounded forces; never hide it
            raise FloatingPointError(f"the state became non-finite: {obs}")
        self._state = tuple(obs.tolist())
        info = {"stage_cost": float(cost),
                "constraint_violation": bool(abs(self._state[2]) > math.pi),
                "action_clipped": u != u_raw,
                "applied_force": u}
        if self.render_mode == "human":
            self.render()
        return obs, -float(cost), False, False, info

    def render(self) -> NDArray[np.uint8] | None:
        """Draw the cart-pole: an RGB array ``(400, 600, 3)`` or a pygame window."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; "
                            'pass render_mode="rgb_array" or "human" to gym.make')
            return None
        if self._state is None:
            raise RuntimeError("render() called before reset(): call env.reset() first")
        if self._renderer is None:
            from riskmpc.envs.rendering import CartPoleRenderer

            self._renderer = CartPoleRenderer(self.render_mode, self.metadata["render_fps"])
        return self._renderer.draw(self._state, self._params.length)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _as_params(value: Any, name: str) -> CartPoleParams:
    if isinstance(value, CartPoleParams):
        return value
    try:
        m, l = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (mass [kg], length [m]), got {value!r}") from None
    try:
        return CartPoleParams(m, l)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None


def _as_force(action: Any) -> float:
    try:
        arr = np.asarray(action, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"action must be a number or an array of shape (1,), got {action!r}") from None
    if arr.shape not in ((), (1,)):
        raise ValueError(f"action must have shape (1,) (or be a scalar), got shape {arr.shape}")
    u = float(arr.reshape(()))
    if not math.isfinite(u):
        raise ValueError(f"action must be finite, got {u}")
    return u
