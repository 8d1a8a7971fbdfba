"""``gym.make_vec("riskmpc/HiddenCartPole-v0", num_envs=N)``: N cart-poles in one batched step.

:class:`HiddenCartPoleVectorEnv` is the registration's ``vector_entry_point`` (as Gymnasium's
``CartPoleVectorEnv`` is ``CartPole-v1``'s). Env ``i`` of it is exactly
:class:`~riskmpc.envs.HiddenCartPoleEnv` as ``gymnasium.vector.SyncVectorEnv`` would run it
(seeded ``seed + i``, ``TimeLimit`` of the registration, next-step autoreset), bit for bit:
the same task settings (:class:`~riskmpc.envs.cartpole.TaskSettings`), the same theta draws
(:func:`~riskmpc.envs.cartpole.episode_params`, one generator per env), the same RK4 and
stage cost, compiled by numba from their one source
(:func:`riskmpc.envs.dynamics.rk4_components`, :func:`riskmpc.envs.model.stage_cost_terms`)
with libm's ``sin``, ``cos`` and ``pow`` as CPython uses them, and the same constraint
flags (:meth:`~riskmpc.envs.CartPoleModel.violations`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from riskmpc import trig
from riskmpc.envs import dynamics
from riskmpc.envs.cartpole import RESET_OPTIONS, TaskSettings, episode_params, in_prior, initial_state
from riskmpc.envs.inputs import as_params, as_seed, reset_options
from riskmpc.envs.model import CartPoleModel, CartPoleParams, constraint_flags, stage_cost_terms
from riskmpc.jit import jit

# The project's kernel flags (riskmpc.jit): strict IEEE arithmetic, so that the compiled
# step rounds as the Python one does, cold cache or warm.
_inline = jit(inline=True)
_accelerations = _inline(dynamics.accelerations)
_rk4_components = _inline(dynamics.rk4_components)
_stage_cost_terms = _inline(stage_cost_terms)
_constraint_flags = _inline(constraint_flags)


_sin, _cos = trig.sin, trig.cos  # as the single env's step

#: Layout of the constants array of :func:`_step_rows`.
(C_NOISE, C_DT, C_CART, C_GRAV, C_W, C_TARGET, C_R, C_TWO, C_BOUND, C_TRACK, C_TERMINATE,
 C_MAX_STEPS, N_CONSTANTS) = (0, 1, 2, 3, 4, 8, 12, 13, 14, 15, 16, 17, 18)

#: Rows of the float and bool outputs of :func:`_step_rows`.
F_COST, F_REWARD, F_FORCE = 0, 1, 2
B_ANGLE, B_TRACK, B_CLIPPED, B_TERMINATED, B_TRUNCATED = 0, 1, 2, 3, 4
#: Bits of the status :func:`_step_rows` returns (-1: a non-finite action, nothing done).
S_NONFINITE, S_EXHAUSTED, S_DONE = 1, 2, 4


def step_constants(model: CartPoleModel, terminate_on_track_limit: bool,
                   max_episode_steps: int | None) -> NDArray[np.float64]:
    """The numbers :func:`_step_rows` reads (see ``C_*``). The squares' exponent 2.0 travels
    here, at run time, so that the compiled cost calls libm's ``pow`` as CPython's
    ``float ** 2`` does (:func:`riskmpc.envs.model.stage_cost_terms`); no time limit is
    ``inf`` steps."""
    return np.array([model.noise_std, model.dt, model.cart_mass, model.gravity,
                     *model.state_weights, *model.target, model.control_weight, 2.0,
                     model.force_bound, model.track_bound, float(terminate_on_track_limit),
                     math.inf if max_episode_steps is None else float(max_episode_steps)])


@jit
def _step_rows(state, u_raw, theta, blocks, pos, autoreset, steps, c, out, floats,
               bools):  # pragma: no cover (compiled)
    """One step of every env ``i`` that is not ``autoreset[i]`` (those are left to the
    reset: their outputs are 0 / False), as the single env's ``step`` under ``TimeLimit``.

    The force ``u_raw[i]`` clipped to the bound; the stage cost of the state before the
    step and the reward; the RK4 step with ``theta[i]`` plus ``noise_std`` times the env's
    next standard-normal row ``blocks[i, pos[i]]`` into ``out[i]``; the constraint flags of
    the new state; terminated (off the track, if it ends episodes) and truncated
    (``steps[i] + 1 >= max_episode_steps``). ``floats (3, N)`` and ``bools (5, N)`` get
    the ``F_*`` / ``B_*`` rows; ``c``: :func:`step_constants`.

    Returns -1 (and changes nothing) if an action is not finite, else the ``S_*`` bits:
    a new state not finite (``steps`` and ``autoreset`` then left as they were), a noise
    block used up (``pos[i]`` at its end), an episode ended. ``pos``, ``steps`` and
    ``autoreset`` are updated in place.
    """
    n = state.shape[0]
    for i in range(n):
        if not math.isfinite(u_raw[i]):
            return -1
    noise_std, dt, cart_mass, gravity = c[C_NOISE], c[C_DT], c[C_CART], c[C_GRAV]
    weights = (c[C_W], c[C_W + 1], c[C_W + 2], c[C_W + 3])
    target = (c[C_TARGET], c[C_TARGET + 1], c[C_TARGET + 2], c[C_TARGET + 3])
    control_weight, two, bound, track_bound = c[C_R], c[C_TWO], c[C_BOUND], c[C_TRACK]
    terminate, max_steps = c[C_TERMINATE] > 0.0, c[C_MAX_STEPS]
    rows = blocks.shape[1]
    finite, exhausted, done = True, False, False
    for i in range(n):
        if autoreset[i]:
            floats[F_COST, i] = floats[F_REWARD, i] = floats[F_FORCE, i] = 0.0
            for k in range(5):
                bools[k, i] = False
            continue
        u = min(max(u_raw[i], -bound), bound)
        p, pd, q, qd = state[i, 0], state[i, 1], state[i, 2], state[i, 3]
        cost = _stage_cost_terms(p, pd, q, qd, u, weights, target, control_weight, two)
        floats[F_COST, i], floats[F_REWARD, i], floats[F_FORCE, i] = cost, -cost, u
        nxt = _rk4_components(p, pd, q, qd, u, theta[i, 0], theta[i, 1], dt, cart_mass,
                              gravity, _sin, _cos, _accelerations)
        if noise_std > 0.0:
            k = pos[i]
            for j in range(4):
                out[i, j] = nxt[j] + noise_std * blocks[i, k, j]
            pos[i] = k + 1
            exhausted = exhausted or k + 1 == rows
        else:
            for j in range(4):
                out[i, j] = nxt[j]
        for j in range(4):
            finite = finite and math.isfinite(out[i, j])
        angle, track = _constraint_flags(out[i, 0], out[i, 2], track_bound)
        bools[B_ANGLE, i], bools[B_TRACK, i], bools[B_CLIPPED, i] = angle, track, u != u_raw[i]
        bools[B_TERMINATED, i] = track and terminate
        bools[B_TRUNCATED, i] = steps[i] + 1 >= max_steps
    status = S_EXHAUSTED if exhausted else 0
    if not finite:
        return status | S_NONFINITE
    for i in range(n):
        if autoreset[i]:
            autoreset[i] = False
        else:
            steps[i] += 1
            autoreset[i] = bools[B_TERMINATED, i] or bools[B_TRUNCATED, i]
            done = done or autoreset[i]
    return status | S_DONE if done else status


class NoiseStreams:
    """Each env's process noise, drawn ahead from its own generator a block at a time.

    The single env draws ``standard_normal(4)`` once per step; NumPy's generator gives the
    same numbers, and ends in the same state, when ``K`` such rows are drawn at once as
    ``(K, 4)``. So env ``i`` draws a block of ``rows`` steps (its generator's state saved
    before), and a step takes row ``pos[i]``. Before anything else draws from that
    generator (a reset's theta, a new seed, a user through ``np_random``), :meth:`sync`
    brings it back to where the single env's would be: the saved state, then the
    ``pos[i]`` rows used, drawn again; a used-up block needs nothing. So each generator's
    sequence of draws is the single env's, whatever comes between.
    """

    def __init__(self, num_envs: int, rows: int) -> None:
        self.rows = rows
        self.blocks = np.zeros((num_envs, rows, 4))
        self.pos = np.full(num_envs, rows, dtype=np.int64)  # rows used; == rows: none left
        self._saved: list[Mapping[str, Any] | None] = [None] * num_envs

    def sync(self, i: int, rng: np.random.Generator) -> None:
        """Bring env ``i``'s generator to the single env's position; its block is dropped."""
        saved, used = self._saved[i], int(self.pos[i])
        if saved is not None and used < self.rows:
            rng.bit_generator.state = saved
            if used:
                rng.standard_normal((used, 4))
        self.drop(i)

    def drop(self, i: int) -> None:
        """Forget env ``i``'s block (its generator is replaced, or in step already)."""
        self._saved[i] = None
        self.pos[i] = self.rows

    def refill(self, rngs: list[np.random.Generator]) -> None:
        """A new block for every env whose block is used up (its generator is in step)."""
        for i in map(int, np.flatnonzero(self.pos >= self.rows)):
            rng = rngs[i]
            self._saved[i] = rng.bit_generator.state
            rng.standard_normal(out=self.blocks[i])
            self.pos[i] = 0


class HiddenCartPoleVectorEnv(VectorEnv):
    """``num_envs`` independent :class:`~riskmpc.envs.HiddenCartPoleEnv`, stepped as one batch.

    ``gym.make_vec("riskmpc/HiddenCartPole-v0", num_envs=N,
    vectorization_mode="vector_entry_point")`` builds it with the registration's 100-step
    limit; it takes the single env's keyword arguments (``params``, ``track_limit``, ...,
    applied to every env). Built directly, ``max_episode_steps=None`` means no time limit,
    as for the unwrapped single env.

    - Spaces: ``single_action_space`` / ``single_observation_space`` are the single env's;
      ``action_space`` is ``Box((N, 1), float32)`` (actions of shape ``(N,)`` are accepted
      too), ``observation_space`` ``Box((N, 4), float64)``.
    - Each env draws its own theta from the prior at each of its resets (or the fixed
      ``params``), hidden as in the single env: never in the observation or ``info``;
      ``hidden_params`` / ``initial_params`` (tuples of :class:`CartPoleParams`, one per
      env) and ``params_in_prior`` (bool ``(N,)``) are there for harnesses and oracles.
    - ``reset(seed=s)`` seeds env ``i`` with ``s + i`` (a list of N seeds: env ``i`` with
      ``seed[i]``), as ``SyncVectorEnv`` seeds its envs; each env has its own generator
      (``np_random``: the tuple of them, as ``SyncVectorEnv.np_random``). ``options`` as
      the single env's: ``params`` ((2,) for every env, or (N, 2)), ``initial_state``
      ((4,) or (N, 4)), and Gymnasium's ``reset_mask`` (bool ``(N,)``: reset only those
      envs). They apply to that reset only: an autoreset draws theta afresh (or uses the
      constructor's ``params``) and starts hanging down at rest, as a single env's
      ``reset()`` without options does under ``SyncVectorEnv``.
    - Autoreset is Gymnasium 1.x's next-step mode (``metadata["autoreset_mode"]``): the
      step after an env ended resets it, ignores its action and returns its first
      observation with reward 0, not terminated, not truncated.
    - ``info`` holds the single env's keys as ``(N,)`` arrays, each with its ``_key`` mask
      (False for an env reset in that step), as ``SyncVectorEnv`` gathers them.
    - Non-finite actions, or actions of the wrong shape, raise ``ValueError`` and leave
      every env as it was.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20,
                "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, max_episode_steps: int | None = None,
                 render_mode: str | None = None, **settings: Any) -> None:
        """``settings``: the single env's keyword arguments (``mass_bounds``,
        ``length_bounds``, ``noise_std``, ``force_limit``, ``track_limit``,
        ``terminate_on_track_limit``, ``params``, ``param_schedule``, ``model``; see
        :class:`~riskmpc.envs.HiddenCartPoleEnv`), the same for every env."""
        if not _is_count(num_envs):
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if max_episode_steps is not None and not _is_count(max_episode_steps):
            raise ValueError(f"max_episode_steps must be an integer >= 1 or None, got "
                             f"{max_episode_steps!r}")
        unknown = sorted(set(settings) - set(TaskSettings.KEYWORDS))
        if unknown:
            raise TypeError(f"unknown argument(s) {unknown}; the env takes num_envs, "
                            f"max_episode_steps, render_mode, {', '.join(TaskSettings.KEYWORDS)}")
        task = TaskSettings.parse(self.metadata["render_modes"], render_mode, **settings)
        self.num_envs = n = int(num_envs)
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.render_mode = render_mode
        self.model: CartPoleModel = task.model
        self.terminate_on_track_limit = task.terminate_on_track_limit
        self.param_schedule = task.param_schedule
        self._fixed_params = task.params
        self.single_action_space, self.single_observation_space = task.spaces()
        self.action_space = batch_space(self.single_action_space, n)
        self.observation_space = batch_space(self.single_observation_space, n)
        self._constants = step_constants(self.model, self.terminate_on_track_limit,
                                         self.max_episode_steps)
        rows = min(self.max_episode_steps or MAX_BLOCK_ROWS, MAX_BLOCK_ROWS)
        self._noise = NoiseStreams(n, rows if self.model.noise_std > 0.0 else 1)
        self._rngs: list[np.random.Generator | None] = [None] * n
        self._seeds: list[int | None] = [None] * n
        self._state: NDArray[np.float64] | None = None
        self._theta = np.zeros((n, 2))
        self._params: list[CartPoleParams | None] = [None] * n
        self._initial_params: list[CartPoleParams | None] = [None] * n
        self._steps = np.zeros(n, dtype=np.int64)
        self._autoreset = np.zeros(n, dtype=np.bool_)
        self._any_reset = False
        self._refill = True
        self._all = np.ones(n, dtype=np.bool_)
        self._renderers: list[Any] | None = None

    # --- ground truth, for harnesses and oracles only --------------------------------
    @property
    def hidden_params(self) -> tuple[CartPoleParams, ...]:
        """The true theta in force now in each env (evaluation only)."""
        return tuple(self._after_reset(self._params, "hidden_params"))

    @property
    def initial_params(self) -> tuple[CartPoleParams, ...]:
        """The true theta each env's episode started with (evaluation only)."""
        return tuple(self._after_reset(self._initial_params, "initial_params"))

    @property
    def params_in_prior(self) -> NDArray[np.bool_]:
        """Per env, whether every true theta of its episode lies in the prior support."""
        return np.array([in_prior(self.model, p, self.param_schedule)
                         for p in self._after_reset(self._initial_params, "params_in_prior")])

    def _after_reset(self, values: list[CartPoleParams | None], name: str) -> list[CartPoleParams]:
        if self._state is None:
            raise RuntimeError(f"{name} is set by reset(); call env.reset() first")
        return values  # type: ignore[return-value]

    # --- random numbers -------------------------------------------------------------------
    @property  # type: ignore[misc]
    def np_random(self) -> tuple[np.random.Generator, ...]:  # type: ignore[override]
        """Each env's generator (theta draws and noise), as ``SyncVectorEnv.np_random``;
        each in the state its single env's would be in."""
        for i in range(self.num_envs):
            self._sync(i)
        return tuple(self._rngs)  # type: ignore[arg-type]

    @property
    def np_random_seed(self) -> tuple[int | None, ...]:  # type: ignore[override]
        """Each env's seed (-1 or None where unknown), as ``SyncVectorEnv.np_random_seed``."""
        for i in range(self.num_envs):
            self._rng(i)  # makes the generators that do not exist yet
        return tuple(self._seeds)

    def _rng(self, i: int) -> np.random.Generator:
        rng = self._rngs[i]
        if rng is None:  # as Env.np_random: made, with a random seed, when first needed
            rng, self._seeds[i] = seeding.np_random()
            self._rngs[i] = rng
        return rng

    def _sync(self, i: int) -> np.random.Generator:
        """Env ``i``'s generator, in step with its single env's (before any other draw)."""
        rng = self._rng(i)
        self._noise.sync(i, rng)
        self._refill = True
        return rng

    # --- Gymnasium API ------------------------------------------------------------------
    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Start an episode in every env (or in those of ``options["reset_mask"]``)."""
        n = self.num_envs
        seeds = self._per_env_seeds(seed)
        options = reset_options(options, (*RESET_OPTIONS, "reset_mask"))
        mask = self._reset_mask(options.pop("reset_mask", None))
        params = self._per_env(options.get("params"), 2, "params")
        x0 = self._per_env(options.get("initial_state"), 4, "initial_state")
        if self._state is None and not mask.all():
            raise ValueError("options['reset_mask'] needs a full reset() first")
        rows = [int(i) for i in np.flatnonzero(mask)]
        checked = {i: (None if params[i] is None else as_params(params[i], "options['params']"),
                       initial_state(x0[i])) for i in rows}  # every env checked before any changes
        state = np.zeros((n, 4)) if self._state is None else self._state.copy()
        for i in rows:
            self._start(i, state, seeds[i], *checked[i])
        self._state = state
        self._autoreset[mask] = False
        self._any_reset = bool(self._autoreset.any())
        return state.copy(), {}

    def step(self, actions: Any) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                          NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]]:
        """Step every env with its force ``actions[i]`` [N] (an env that ended in the previous
        step is reset instead); ``(obs (N, 4), rewards, terminations, truncations, info)``."""
        if self._state is None:
            raise RuntimeError("step() called before reset(): call env.reset() first")
        n = self.num_envs
        u_raw = self._forces(actions)
        any_reset = self._any_reset
        resetting = self._autoreset.copy() if any_reset else None
        active = ~resetting if any_reset else self._all  # type: ignore[operator]
        if self.param_schedule is not None:
            _check_finite(u_raw)  # before theta moves on (else the kernel checks)
            self._follow_schedule(active)
        noise = self._noise
        if self._refill and self.model.noise_std > 0.0:
            noise.refill([self._rng(i) for i in range(n)])
            self._refill = False
        state, floats = np.empty((n, 4)), np.empty((3, n))
        bools = np.empty((5, n), dtype=np.bool_)
        status = _step_rows(self._state, u_raw, self._theta, noise.blocks, noise.pos,
                            self._autoreset, self._steps, self._constants, state, floats, bools)
        if status < 0:
            _check_finite(u_raw)
        self._refill = bool(status & S_EXHAUSTED)
        if status & S_NONFINITE:  # cannot happen for bounded forces; never hide it
            raise FloatingPointError(f"the state became non-finite: {state[active]}")
        if resetting is not None:  # next-step autoreset, as SyncVectorEnv calls env.reset()
            for i in map(int, np.flatnonzero(resetting)):
                self._start(i, state, None, None, None)
        self._state = state
        self._any_reset = bool(status & S_DONE)
        info: dict[str, Any] = {}
        if any_reset and not active.any():
            return state.copy(), floats[F_REWARD], bools[B_TERMINATED], bools[B_TRUNCATED], info
        for key, value in (("stage_cost", floats[F_COST]), ("constraint_violation", bools[B_ANGLE]),
                           ("track_violation", bools[B_TRACK]), ("action_clipped", bools[B_CLIPPED]),
                           ("applied_force", floats[F_FORCE])):
            info[key], info[f"_{key}"] = value, active.copy()
        return state.copy(), floats[F_REWARD], bools[B_TERMINATED], bools[B_TRUNCATED], info

    def render(self) -> tuple[NDArray[np.uint8], ...] | None:
        """One RGB frame ``(400, 600, 3)`` per env (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            from gymnasium import logger

            logger.warn('render() called without a render_mode; pass render_mode="rgb_array" '
                        "to gym.make_vec")
            return None
        if self._state is None:
            raise RuntimeError("render() called before reset(): call env.reset() first")
        if self._renderers is None:
            from riskmpc.envs.rendering import CartPoleRenderer

            self._renderers = [CartPoleRenderer(self.render_mode, self.metadata["render_fps"])
                               for _ in range(self.num_envs)]
        return tuple(r.draw(tuple(x), p.length)  # type: ignore[union-attr]
                     for r, x, p in zip(self._renderers, self._state.tolist(), self._params, strict=True))

    def close_extras(self, **kwargs: Any) -> None:
        for r in self._renderers or ():
            r.close()
        self._renderers = None

    # --- the per-env parts ----------------------------------------------------------------
    def _start(self, i: int, state: NDArray[np.float64], seed: int | None,
               params: CartPoleParams | None, x0: tuple[float, float, float, float] | None) -> None:
        """A new episode of env ``i``, as the single env's ``reset(seed, options)`` (with
        ``params`` and ``x0`` checked, or None): its theta and start state."""
        if seed is not None:
            self._noise.drop(i)
            self._rngs[i], self._seeds[i] = seeding.np_random(seed)
        params = episode_params(params, self._fixed_params, self.model, self._sync(i))
        self._params[i] = self._initial_params[i] = params
        self._theta[i] = params.mass, params.length
        state[i] = initial_state(x0)
        self._steps[i] = 0

    def _follow_schedule(self, active: NDArray[np.bool_]) -> None:
        """theta of each stepping env from the schedule at its time, as the single env."""
        schedule, dt = self.param_schedule, self.model.dt
        assert schedule is not None, "called only with a schedule"
        for i in np.flatnonzero(active):
            initial = self._initial_params[i]
            assert initial is not None, "every stepping env was reset"
            params = schedule.theta_at(int(self._steps[i]), dt, initial)
            self._params[i] = params
            self._theta[i] = params.mass, params.length

    def _per_env_seeds(self, seed: Any) -> list[int | None]:
        n = self.num_envs
        if seed is None:
            return [None] * n
        if isinstance(seed, (list, tuple)):
            if len(seed) != n:
                raise ValueError(f"seed as a list must have num_envs = {n} entries, got {len(seed)}")
            return [None if s is None else as_seed(s) for s in seed]
        first = as_seed(seed)
        return [first + i for i in range(n)]  # type: ignore[operator]

    def _reset_mask(self, mask: Any) -> NDArray[np.bool_]:
        if mask is None:
            return np.ones(self.num_envs, dtype=np.bool_)
        if (not isinstance(mask, np.ndarray) or mask.dtype != np.bool_
                or mask.shape != (self.num_envs,) or not mask.any()):
            raise ValueError(f"options['reset_mask'] must be a bool array of shape "
                             f"({self.num_envs},) with at least one True, got {mask!r}")
        return mask

    def _per_env(self, value: Any, width: int, name: str) -> list[Any]:
        """A reset option for every env (one value for all, or one row per env)."""
        n = self.num_envs
        if value is None or isinstance(value, CartPoleParams):
            return [value] * n
        if (isinstance(value, (list, tuple)) and len(value) == n
                and all(isinstance(v, CartPoleParams) for v in value)):
            return list(value)
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            return [value] * n  # the single env's check names the problem
        if arr.shape == (n, width):
            return list(arr)
        if arr.ndim == 2:
            raise ValueError(f"options[{name!r}] must have shape ({width},) or "
                             f"(num_envs = {n}, {width}), got {arr.shape}")
        return [value] * n

    def _forces(self, actions: Any) -> NDArray[np.float64]:
        """The forces ``(N,)`` [N] of ``actions`` ``(N, 1)`` or ``(N,)`` (finiteness is
        checked by the kernel, before it changes anything)."""
        n = self.num_envs
        arr = np.asarray(actions)
        if arr.dtype.kind not in "biuf":
            raise ValueError(f"actions must be real numbers of shape ({n}, 1) or ({n},), "
                             f"got {actions!r}")
        if arr.shape != (n, 1) and arr.shape != (n,):
            raise ValueError(f"actions must have shape ({n}, 1) or ({n},), got shape {arr.shape}")
        return arr.astype(np.float64).reshape(n)


#: Noise rows drawn ahead per env at most (a 100-step episode draws its noise at once).
MAX_BLOCK_ROWS = 1000


def _check_finite(u: NDArray[np.float64]) -> None:
    bad = np.flatnonzero(~np.isfinite(u))
    if bad.size:
        raise ValueError(f"actions must be finite, got {u[bad].tolist()} for env(s) {bad.tolist()}")


def _is_count(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, np.integer)) and bool(value >= 1)
