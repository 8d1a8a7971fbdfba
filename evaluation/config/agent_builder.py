"""How the harness builds agents: the one place that loads an agent's class for a worker
process, gives the oracle its theta and checks a run's agent configs before it starts.

An agent whose :class:`~riskmpc.agents.diagnostics.AgentTraits` say
``requires_true_params`` is built with ``params=(m, l)``: in an episode the episode's true
theta, when a config is only checked (before the run, or for ``provenance.json``) the
centre of the prior box (:func:`stand_in_theta`).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskmpc.agents.base import ConfigError
from riskmpc.agents.registry import (
    AgentLoadError,
    DuplicateAgentError,
    agent_target,
    agent_traits,
    is_interrupt,
    load_agent_class,
    needs_probe,
    probe,
)
from riskmpc.envs.model import CartPoleModel
from riskmpc.evaluation.config.presets import PresetError, RunConfig

#: The build probe's code (:func:`riskmpc.agents.registry.probe`): build agent ``ARGS[0]``
#: from the pickled ``(model, config, theta)``; a bad config passes (the caller's own
#: build raises it, as bad input).
_BUILD_PROBE = """
import pickle
from riskmpc.agents.base import ConfigError
from riskmpc.agents.registry import load_agent_class
from riskmpc.evaluation.config.agent_builder import build_agent
model, config, theta = pickle.loads(STDIN)
try:
    build_agent(load_agent_class(ARGS[0]), model, config, theta)
except ConfigError:
    pass
"""


@functools.cache
def agent_class(name: str) -> Any:
    """The class (or factory) registered as ``name``, loaded once per process (the
    registry scans every installed distribution); raises what
    :func:`~riskmpc.agents.registry.load_agent_class` raises."""
    return load_agent_class(name)


def stand_in_theta(model: CartPoleModel) -> NDArray[np.float64]:
    """``(2,)`` [kg, m]: the centre of the prior box, the theta an oracle is built with
    when only its config is checked."""
    return (model.prior_low + model.prior_high) / 2


def agent_kwargs(cls: Any, config: dict[str, Any], theta: ArrayLike,
                 param_schedule: Any = None) -> dict[str, Any]:
    """The keyword arguments that build ``cls``: ``config``, plus, if the agent requires
    the true parameters, ``params=theta`` as a tuple ``(m, l)`` and, when theta changes
    during the episode, ``param_schedule`` (the env's ``((time [s], (m, l)), ...)``)."""
    kwargs = dict(config)
    if agent_traits(cls).requires_true_params:
        kwargs["params"] = tuple(np.asarray(theta, dtype=float).tolist())
        if param_schedule is not None:
            kwargs["param_schedule"] = param_schedule
    return kwargs


def build_agent(cls: Any, model: CartPoleModel, config: dict[str, Any], theta: ArrayLike,
                param_schedule: Any = None) -> Any:
    """An agent of class (or factory) ``cls`` built from the public ``model`` and
    ``config`` for an episode whose true theta is ``theta (2,)`` [kg, m] and, if it
    changes, ``param_schedule`` (both seen only by an agent that requires them)."""
    return cls(model, **agent_kwargs(cls, config, theta, param_schedule))


def check_agents(config: RunConfig) -> dict[str, str]:
    """Build every agent of ``config`` once to check its config before anything runs.

    Returns ``{agent: error}`` for agents that cannot be loaded (a broken plug-in or a
    name registered twice) or built (a constructor that crashes): they fail alone, their
    episodes are recorded with this error. A plug-in is built in a probe process first
    (:func:`riskmpc.agents.registry.probe`): a constructor that ends its process or hangs
    breaks that agent alone, not this process.

    Raises:
        PresetError: an agent's config is invalid (unknown key or bad value).
    """
    model = config.env.model()
    broken: dict[str, str] = {}
    for name in config.agents:
        try:
            cls = load_agent_class(config.agent_class(name))  # not cached: plug-ins may change
        except (AgentLoadError, DuplicateAgentError) as exc:
            broken[name] = str(exc)
            continue
        agent_config = dict(config.agent_configs.get(name, {}))
        if needs_probe(agent_target(config.agent_class(name))):
            failure = probe(_BUILD_PROBE, (config.agent_class(name),), f"building agent {name!r}",
                            (model, agent_config, stand_in_theta(model)))
            if failure is not None:
                broken[name] = f"agent {name!r} could not be built: {failure}"
                continue
        try:
            build_agent(cls, model, agent_config, stand_in_theta(model))
        except ConfigError as exc:
            raise PresetError(f"[agent.{name}]: {exc}") from None
        except BaseException as exc:  # a plug-in whose constructor crashes fails alone too
            if is_interrupt(exc):
                raise
            broken[name] = f"agent {name!r} could not be built: {type(exc).__name__}: {exc}"
    return broken
