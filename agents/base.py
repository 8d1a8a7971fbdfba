"""The Agent protocol, a base class with SB3-style ``predict``, and config validation.

The contract's data types (an agent class's :class:`AgentTraits`, the :class:`Diagnostics`
schema) are in :mod:`riskmpc.agents.diagnostics`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
from collections.abc import Iterable
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskmpc.agents.config import config_fields
from riskmpc.agents.diagnostics import AgentTraits, Diagnostics
from riskmpc.envs.model import CartPoleModel


class ConfigError(TypeError, ValueError):
    """An agent's configuration is invalid (unknown key or bad value).

    Both a ``ValueError`` and a ``TypeError``, so it is caught as either.
    """


@runtime_checkable
class Agent(Protocol):
    """What the harness drives. An agent updates its own estimator from the observation
    sequence and its own previous action.

    ``traits`` (a class attribute) tells the harness how to build and select the agent
    (:class:`~riskmpc.agents.diagnostics.AgentTraits`: given the true theta? a benchmark
    peer?); :class:`BaseAgent` sets the plain default. The harness reads it only through
    :func:`riskmpc.agents.registry.agent_traits`, which also accepts a minimal plug-in
    without it (as ``AgentTraits()``). ``diagnostics()`` follows the documented schema
    :class:`~riskmpc.agents.diagnostics.Diagnostics` (every key optional).
    """

    traits: ClassVar[AgentTraits]

    def reset(self, observation: ArrayLike, *, seed: int | None = None) -> None:
        """Start an episode whose first observation is ``observation (4,)``."""

    def act(self, observation: ArrayLike) -> NDArray[np.float32]:
        """Force [N] to apply now, shape ``(1,)``, within the model's force bound."""

    def diagnostics(self) -> Diagnostics:
        """What the agent knows of itself after the last ``act``: the keys of
        :class:`~riskmpc.agents.diagnostics.Diagnostics` it has (estimate, radius, ...)."""


def check_config_keys(config_cls: type, agent_name: str, keys: Iterable[str]) -> None:
    """Raise :class:`ConfigError`, naming the allowed keys, if one of ``keys`` is not a
    field of the ``config_cls`` dataclass (:func:`riskmpc.agents.config.config_fields`)."""
    fields = config_fields(config_cls) or set()
    unknown = sorted(set(keys) - fields)
    if unknown:
        raise ConfigError(f"unknown config key(s) {unknown} for agent {agent_name!r}; "
                          f"allowed: {sorted(fields)}")


def build_config(config_cls: type, agent_name: str, config: dict[str, Any]) -> Any:
    """Make a ``config_cls`` dataclass from ``config``; its keys are checked by
    :func:`check_config_keys`, its values by the dataclass (both raise :class:`ConfigError`)."""
    check_config_keys(config_cls, agent_name, config)
    try:
        return config_cls(**config)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"agent {agent_name!r}: {exc}") from exc


class BaseAgent:
    """Shared plumbing: config handling, input checks and SB3's ``predict``.

    Subclasses set ``name`` and ``Config`` (a dataclass whose fields are exactly the
    agent's config keys, validated in ``__post_init__``; built from the sections of
    :mod:`riskmpc.agents.config`) and implement :meth:`_reset` and :meth:`_act`.
    ``traits`` is the plain :class:`~riskmpc.agents.diagnostics.AgentTraits` (the oracle
    and the benchmark peer override it).
    """

    name: ClassVar[str] = "base"
    traits: ClassVar[AgentTraits] = AgentTraits()
    #: whether ``act`` does BLAS work (then it runs with BLAS limited to one thread); the MPC
    #: agents' compiled kernels use none
    uses_blas: ClassVar[bool] = True

    @dataclasses.dataclass(frozen=True)
    class Config:
        pass

    def __init__(self, model: CartPoleModel, **config: Any) -> None:
        if not isinstance(model, CartPoleModel):
            raise TypeError(f"model must be a riskmpc.envs.CartPoleModel, got {type(model).__name__}")
        self.model = model
        self.config = build_config(type(self).Config, self.name, config)
        self._started = False

    @classmethod
    def check_config_keys(cls, keys: Iterable[str]) -> None:
        """Raise :class:`ConfigError` if this agent does not accept one of ``keys`` (without
        building it: values are checked when it is built)."""
        check_config_keys(cls.Config, cls.name, keys)

    # --- to implement ---------------------------------------------------------------
    def _reset(self, observation: NDArray[np.float64], seed: int | None) -> None:
        raise NotImplementedError

    def _act(self, observation: NDArray[np.float64]) -> float:
        raise NotImplementedError

    # --- public ------------------------------------------------------------------------
    def reset(self, observation: ArrayLike, *, seed: int | None = None) -> None:
        """Start an episode at ``observation (4,)``; ``seed`` fixes the agent's own randomness."""
        self._reset(_as_observation(observation), None if seed is None else int(seed))
        self._started = True

    def act(self, observation: ArrayLike) -> NDArray[np.float32]:
        """Force [N] for ``observation (4,)``, shape ``(1,)``, clipped to the force bound.

        Runs with BLAS limited to one thread if the agent :attr:`uses_blas` (see
        :func:`_blas_controller`).
        """
        if not self._started:
            raise RuntimeError(f"{self.name}: act() called before reset(observation)")
        with (_blas_controller().limit(limits=1, user_api="blas") if self.uses_blas
              else contextlib.nullcontext()):
            u = float(self._act(_as_observation(observation)))
        bound = self.model.force_bound
        if not np.isfinite(u):
            raise FloatingPointError(f"{self.name} produced a non-finite action {u}")
        return np.array([min(max(u, -bound), bound)], dtype=np.float32)

    def diagnostics(self) -> Diagnostics:
        """Nothing by default (see :class:`~riskmpc.agents.diagnostics.Diagnostics`)."""
        return {}

    def predict(self, observation: ArrayLike, state: tuple[NDArray[np.int64], ...] | None = None,
                episode_start: ArrayLike | None = None, deterministic: bool = True
                ) -> tuple[NDArray[np.float32], tuple[NDArray[np.int64], ...]]:
        """SB3's ``PolicyPredictor.predict``, for ``n >= 1`` environments.

        ``observation`` is ``(4,)`` or a batch ``(n, 4)`` from an ``n``-env VecEnv. Each env
        index ``i`` has its own agent (env 0 is this one, the others are copies of it made at
        the first batched call), reset where ``episode_start[i]`` is true (and before its first
        step): ``n`` episodes run side by side without sharing an estimator.

        Reproducible: the ``j``-th episode of env ``i`` in a rollout is reset with the seed
        :func:`predict_seed` ``(seed, i, j)`` (``seed``: :attr:`predict_root_seed`, 0 unless
        set). The returned state is ``(episodes (n,),)``, the episodes each env has started;
        pass it back (as ``evaluate_policy`` does): ``state=None`` starts a rollout, so two
        ``evaluate_policy`` runs on equally seeded VecEnvs give the same numbers.
        ``deterministic`` is ignored: an agent's own ``Config`` says how it acts.

        Returns:
            ``(action, state)``: action ``(1,)`` for a ``(4,)`` observation, else ``(n, 1)``
            forces [N].
        """
        obs = np.asarray(observation, dtype=float)
        batched = obs.ndim == 2
        batch = obs if batched else obs[None, :]
        n = batch.shape[0]
        agents = self._env_agents(n)
        episodes = (np.zeros(n, dtype=np.int64) if state is None
                    else np.array(state[0], dtype=np.int64).reshape(-1))
        if episodes.shape != (n,):
            raise ValueError(f"{self.name}: state is for {episodes.size} environments, the "
                             f"observation for {n}; pass back the state predict returned")
        starts = (np.zeros(n, dtype=bool) if episode_start is None
                  else np.asarray(episode_start, dtype=bool).reshape(-1))
        if starts.shape != (n,):
            raise ValueError(f"{self.name}: episode_start has {starts.size} entries for {n} "
                             "observations")
        actions = np.empty((n, 1), dtype=np.float32)
        for i, (agent, x) in enumerate(zip(agents, batch, strict=False)):
            if starts[i] or not agent._started:
                agent.reset(x, seed=predict_seed(self.predict_root_seed, i, int(episodes[i])))
                episodes[i] += 1
            actions[i] = agent.act(x)
        return (actions if batched else actions[0]), (episodes,)

    #: The root of :meth:`predict`'s episode seeds (set it to draw other episodes).
    predict_root_seed: int = 0

    def _env_agents(self, n: int) -> list[BaseAgent]:
        """The agents of env indices ``0 .. n-1`` for :meth:`predict`: this one, then copies."""
        agents: list[BaseAgent] = self.__dict__.setdefault("_predict_agents", [self])
        while len(agents) < n:
            agents.append(self._copy_for_predict())
        return agents[:n]

    def _copy_for_predict(self) -> BaseAgent:
        """A fresh agent like this one: same class, model and config (its own state)."""
        fields = dataclasses.fields(self.config)
        config = {f.name: getattr(self.config, f.name) for f in fields if f.init}
        return type(self)(self.model, **config)


def predict_seed(root: int, env_index: int, episode: int) -> int:
    """The reset seed of episode ``episode`` of env ``env_index`` in a :meth:`BaseAgent.predict`
    rollout with root seed ``root`` (a 32-bit draw of ``SeedSequence((root, env_index,
    episode))``: independent streams for every env and episode)."""
    return int(np.random.SeedSequence((root, env_index, episode)).generate_state(1)[0])


@functools.cache
def _blas_controller() -> Any:
    """The process's BLAS thread pools, found once (after the agents' imports loaded them).

    Every ``act`` runs with BLAS limited to one thread: agents work on tiny vectors, where
    OpenBLAS threads only add synchronisation (measured in docs/performance.md).
    """
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def _as_observation(observation: ArrayLike) -> NDArray[np.float64]:
    obs = np.asarray(observation, dtype=float)
    if obs.shape != (4,):
        raise ValueError(f"observation must have shape (4,), got {obs.shape}")
    if not all(map(math.isfinite, obs.tolist())):  # 4 numbers: cheaper than NumPy's reduction
        raise ValueError(f"observation must be finite, got {obs}")
    return obs
