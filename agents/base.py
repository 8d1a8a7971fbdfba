"""The Agent protocol, a base class with SB3-style ``predict``, and config validation.

The contract's data types (an agent class's :class:`AgentTraits`, the :class:`Diagnostics`
schema) are in :mod:`riskmpc.agents.diagnostics`.
"""

from __future__ import annotations

import dataclasses
import functools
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

        Runs with BLAS limited to one thread (see :func:`_blas_controller`).
        """
        if not self._started:
            raise RuntimeError(f"{self.name}: act() called before reset(observation)")
        with _blas_controller().limit(limits=1, user_api="blas"):
            u = float(self._act(_as_observation(observation)))
        bound = self.model.force_bound
        if not np.isfinite(u):
            raise FloatingPointError(f"{self.name} produced a non-finite action {u}")
        return np.array([min(max(u, -bound), bound)], dtype=np.float32)

    def diagnostics(self) -> Diagnostics:
        """Nothing by default (see :class:`~riskmpc.agents.diagnostics.Diagnostics`)."""
        return {}

    def predict(self, observation: ArrayLike, state: Any = None, episode_start: ArrayLike | None = None,
                deterministic: bool = True) -> tuple[NDArray[np.float32], Any]:
        """SB3's ``PolicyPredictor.predict`` for one environment.

        ``observation`` is ``(4,)`` or a batch ``(1, 4)`` from a single-env VecEnv; the
        agent resets itself where ``episode_start`` is true (or before its first call).
        Returns ``(action, state)`` with action ``(1,)`` or ``(1, 1)`` to match.
        """
        obs = np.asarray(observation, dtype=float)
        batched = obs.ndim == 2
        if batched and obs.shape[0] != 1:
            raise ValueError(f"{self.name} is stateful and drives one environment; got a batch of "
                             f"{obs.shape[0]} observations: use a single-env VecEnv (n_envs=1)")
        single = obs[0] if batched else obs
        starting = not self._started or (episode_start is not None
                                         and bool(np.asarray(episode_start).reshape(-1)[0]))
        if starting:
            self.reset(single)
        action = self.act(single)
        return (action[None, :] if batched else action), state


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
    if not np.all(np.isfinite(obs)):
        raise ValueError(f"observation must be finite, got {obs}")
    return obs
