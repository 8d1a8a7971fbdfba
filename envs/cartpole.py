"""The hidden-parameter cart-pole environment, ``riskmpc/HiddenCartPole-v0``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from riskmpc.envs.dynamics import load_step
from riskmpc.envs.inputs import as_params, as_seed, reset_options
from riskmpc.envs.model import CartPoleModel, CartPoleParams, ParamSchedule, check_positive

if TYPE_CHECKING:
    from riskmpc.envs.rendering import CartPoleRenderer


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

    Truncated after 100 steps by the registration's ``TimeLimit``. Terminates only with
    ``terminate_on_track_limit=True``, when the cart leaves the track (``|p| > track_limit``).

    ## Info

    ``stage_cost`` (float), ``constraint_violation`` (bool, ``|q| > pi`` for the new state),
    ``track_violation`` (bool, ``|p| > track_limit`` for the new state; always False
    without a track limit), ``action_clipped`` (bool), ``applied_force`` (float, N).

    ## Task settings

    The paper's task is the default. ``track_limit`` gives the cart a finite track
    (|p| <= p_max); ``force_limit`` changes the actuator's bound (the action space
    follows); both are in the public ``model``, so controllers know them.
    ``param_schedule`` changes the hidden theta during the episode, e.g. a payload
    picked up at t = 2.5 s: ``param_schedule=[(2.5, (0.4, 0.5))]`` (m from the episode's
    theta to 0.4 kg, l to 0.5 m). The schedule is hidden like theta: it is never in the
    model, the observation or ``info``.

    ## Arguments

    | Argument       | Default        | Meaning                                           |
    |----------------|----------------|---------------------------------------------------|
    | render_mode    | None           | "rgb_array" or "human" (pygame, extra ``render``) |
    | mass_bounds    | (0.05, 0.5)    | prior support of m [kg]                           |
    | length_bounds  | (0.25, 1.0)    | prior support of l [m]                            |
    | noise_std      | 0.01           | sigma_w of the process noise                      |
    | force_limit    | 10.0           | actuator bound abs(u) <= force_limit [N]          |
    | track_limit    | None           | track abs(p) <= track_limit [m]; None: unbounded  |
    | terminate_on_track_limit | False | end the episode when the cart leaves the track  |
    | params         | None           | fix theta = (m, l) for every reset                |
    | param_schedule | None           | ``[(time [s], (m, l)), ...]``: theta changes at these times |
    | model          | None           | a whole :class:`CartPoleModel` (not with the five above) |

    ```python
    import gymnasium as gym
    import riskmpc.envs
    env = gym.make("riskmpc/HiddenCartPole-v0", params=(0.2, 0.5))
    ```

    ``gym.make_vec("riskmpc/HiddenCartPole-v0", num_envs=N)`` steps N of them as one batch
    (:class:`~riskmpc.envs.vector.HiddenCartPoleVectorEnv`, bit-identical to N single envs
    under ``SyncVectorEnv``).

    ## Version History

    * v0: initial version, the paper's settings; task settings ``force_limit``,
      ``track_limit``, ``terminate_on_track_limit`` and ``param_schedule`` added with
      defaults that keep the paper's task.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20}

    def __init__(self, render_mode: str | None = None, *,
                 mass_bounds: tuple[float, float] | None = None,
                 length_bounds: tuple[float, float] | None = None,
                 noise_std: float | None = None,
                 force_limit: float | None = None,
                 track_limit: float | None = None,
                 terminate_on_track_limit: bool = False,
                 params: tuple[float, float] | CartPoleParams | None = None,
                 param_schedule: Any = None,
                 model: CartPoleModel | None = None) -> None:
        settings = TaskSettings.parse(
            self.metadata["render_modes"], render_mode, mass_bounds=mass_bounds,
            length_bounds=length_bounds, noise_std=noise_std, force_limit=force_limit,
            track_limit=track_limit, terminate_on_track_limit=terminate_on_track_limit,
            params=params, param_schedule=param_schedule, model=model)
        self.model: CartPoleModel = settings.model
        self.render_mode = render_mode
        self.terminate_on_track_limit = settings.terminate_on_track_limit
        self._fixed_params = settings.params
        self.param_schedule = settings.param_schedule
        self.action_space, self.observation_space = settings.spaces()  # type: ignore[assignment]
        self._state: tuple[float, float, float, float] | None = None
        self._params: CartPoleParams | None = None
        self._initial_params: CartPoleParams | None = None
        self._steps = 0
        self._renderer: CartPoleRenderer | None = None
        load_step()  # the compiled step now, not in an episode's first (timed) step

    # --- ground truth, for harnesses and oracles only --------------------------------
    @property
    def hidden_params(self) -> CartPoleParams:
        """The true ``theta = (m, l)`` in force now (evaluation only); with a
        ``param_schedule`` it changes during the episode."""
        if self._params is None:
            raise RuntimeError("hidden_params is set by reset(); call env.reset() first")
        return self._params

    @property
    def initial_params(self) -> CartPoleParams:
        """The true ``theta`` the episode started with (evaluation only)."""
        if self._initial_params is None:
            raise RuntimeError("initial_params is set by reset(); call env.reset() first")
        return self._initial_params

    @property
    def params_in_prior(self) -> bool:
        """Whether every true theta of the episode (the schedule's too) lies inside the
        model's prior support."""
        return in_prior(self.model, self.initial_params, self.param_schedule)

    # --- Gymnasium API ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Start an episode; ``options`` may hold ``params`` (m, l) and ``initial_state`` (4,)."""
        super().reset(seed=as_seed(seed))
        options = reset_options(options, RESET_OPTIONS)
        params = episode_params(options.get("params"), self._fixed_params, self.model,
                                self.np_random)
        state = initial_state(options.get("initial_state"))
        self._params = self._initial_params = params
        self._state, self._steps = state, 0
        if self.render_mode == "human":
            self.render()
        return np.array(state), {}

    def step(self, action: Any) -> tuple[NDArray[np.float64], float, bool, bool, dict[str, Any]]:
        """Apply force ``action`` [N] for dt; returns ``(obs, reward, terminated, truncated, info)``."""
        if self._state is None or self._params is None:
            raise RuntimeError("step() called before reset(): call env.reset() first")
        u_raw = _as_force(action)
        bound = self.model.force_bound
        u = min(max(u_raw, -bound), bound)
        if self.param_schedule is not None:
            self._params = self.param_schedule.theta_at(self._steps, self.model.dt, self.initial_params)
        m, l = self._params.mass, self._params.length
        model = self.model
        cost = model.stage_cost_scalar(self._state, u)  # reward -c(x_k, u_k): state before the step
        nxt = model.step_scalar(self._state, u, m, l)
        obs = np.array(nxt, dtype=np.float64)
        if model.noise_std > 0.0:
            obs = obs + model.noise_std * self.np_random.standard_normal(4)
        state = tuple(obs.tolist())
        if not all(map(math.isfinite, state)):  # cannot happen for bounded forces; never hide it
            raise FloatingPointError(f"the state became non-finite: {obs}")
        self._state = state
        self._steps += 1
        angle, off_track = model.violations(self._state[0], self._state[2])
        info = {"stage_cost": float(cost),
                "constraint_violation": bool(angle),
                "track_violation": off_track,
                "action_clipped": u != u_raw,
                "applied_force": u}
        if self.render_mode == "human":
            self.render()
        return obs, -float(cost), off_track and self.terminate_on_track_limit, False, info

    def render(self) -> NDArray[np.uint8] | None:
        """Draw the cart-pole: an RGB array ``(400, 600, 3)`` or a pygame window."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; "
                            'pass render_mode="rgb_array" or "human" to gym.make')
            return None
        if self._state is None or self._params is None:
            raise RuntimeError("render() called before reset(): call env.reset() first")
        if self._renderer is None:
            from riskmpc.envs.rendering import CartPoleRenderer

            self._renderer = CartPoleRenderer(self.render_mode, self.metadata["render_fps"])
        return self._renderer.draw(self._state, self._params.length)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


RESET_OPTIONS = ("params", "initial_state")


@dataclass(frozen=True)
class TaskSettings:
    """The plant and task of a :class:`HiddenCartPoleEnv` (and of each env of its vector
    env), checked once: the public ``model``, ``terminate_on_track_limit``, the fixed
    ``params`` (or None: drawn from the prior) and the hidden ``param_schedule``."""

    model: CartPoleModel
    terminate_on_track_limit: bool
    params: CartPoleParams | None
    param_schedule: ParamSchedule | None

    #: The constructor's keyword arguments that :meth:`parse` takes.
    KEYWORDS = ("mass_bounds", "length_bounds", "noise_std", "force_limit", "track_limit",
                "terminate_on_track_limit", "params", "param_schedule", "model")

    @classmethod
    def parse(cls, render_modes: list[str], render_mode: str | None, *,
              mass_bounds: tuple[float, float] | None = None,
              length_bounds: tuple[float, float] | None = None, noise_std: float | None = None,
              force_limit: float | None = None, track_limit: float | None = None,
              terminate_on_track_limit: bool = False, params: Any = None,
              param_schedule: Any = None, model: CartPoleModel | None = None) -> TaskSettings:
        """The constructor's arguments checked (``ValueError`` naming the bad one)."""
        if force_limit is not None:
            force_limit = check_positive("force_limit", force_limit)
        overrides: dict[str, Any]  # the model's keyword arguments that were given
        overrides = {k: v for k, v in (("mass_bounds", mass_bounds),
                                       ("length_bounds", length_bounds),
                                       ("noise_std", noise_std),
                                       ("force_bound", force_limit),
                                       ("track_limit", track_limit)) if v is not None}
        if model is not None and overrides:
            names = sorted("force_limit" if k == "force_bound" else k for k in overrides)
            raise ValueError(f"give either model or {names}, not both")
        model = model if model is not None else CartPoleModel(**overrides)
        if render_mode is not None and render_mode not in render_modes:
            raise ValueError(f"render_mode must be one of {render_modes} or None, got {render_mode!r}")
        if not isinstance(terminate_on_track_limit, (bool, np.bool_)):
            raise ValueError("terminate_on_track_limit must be True or False, got "
                             f"{terminate_on_track_limit!r}")
        if terminate_on_track_limit and model.track_limit is None:
            raise ValueError("terminate_on_track_limit needs a track_limit [m]")
        return cls(model, bool(terminate_on_track_limit),
                   None if params is None else as_params(params, "params"),
                   None if param_schedule is None else ParamSchedule.parse(param_schedule))

    def spaces(self) -> tuple[spaces.Box, spaces.Box]:
        """``(action space, observation space)`` of one env: ``Box(-F, F, (1,), float32)``
        with F the force limit, and the unbounded state ``Box((4,), float64)``."""
        bound = np.float32(self.model.force_bound)
        big = np.finfo(np.float64).max  # unbounded state; finite bounds keep the checkers quiet
        return (spaces.Box(-bound, bound, shape=(1,), dtype=np.float32),
                spaces.Box(-big, big, shape=(4,), dtype=np.float64))


def episode_params(option: Any, fixed: CartPoleParams | None, model: CartPoleModel,
                   rng: np.random.Generator) -> CartPoleParams:
    """The true theta of a new episode: the reset option ``params`` if given, else the
    constructor's fixed ``params``, else a draw from the model's prior with ``rng``."""
    if option is not None:
        return as_params(option, "options['params']")
    if fixed is not None:
        return fixed
    m, l = model.sample_prior(rng)
    return CartPoleParams(float(m), float(l))


def initial_state(x0: Any) -> tuple[float, float, float, float]:
    """The reset option ``initial_state`` checked, or the pole hanging down at rest."""
    if x0 is None:
        return (0.0, 0.0, 0.0, 0.0)
    try:
        arr = np.asarray(x0, dtype=float)
    except (TypeError, ValueError):
        arr = np.full(0, np.nan)  # refused below, naming the option
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"options['initial_state'] must be 4 finite numbers, got {x0!r}")
    return tuple(float(v) for v in arr)  # type: ignore[return-value]


def in_prior(model: CartPoleModel, initial: CartPoleParams, schedule: ParamSchedule | None) -> bool:
    """Whether the episode's every true theta (``initial`` and the schedule's) lies in the
    model's prior support."""
    thetas = [initial.as_array()]
    if schedule is not None:
        thetas += [p.as_array() for _, p in schedule.changes]
    return bool(np.all(model.in_support(np.array(thetas))))


def _as_force(action: Any) -> float:
    try:
        if np.iscomplexobj(action):
            raise TypeError("complex")
        arr = np.asarray(action, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"action must be a number or an array of shape (1,), got {action!r}") from None
    if arr.shape not in ((), (1,)):
        raise ValueError(f"action must have shape (1,) (or be a scalar), got shape {arr.shape}")
    u = float(arr.reshape(()))
    if not math.isfinite(u):
        raise ValueError(f"action must be finite, got {u}")
    return u
