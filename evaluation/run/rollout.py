"""The one episode loop: an agent acting on an env until the episode ends.

Every "run an episode" of the project goes through :func:`run_episode`: the harness's
:func:`~riskmpc.evaluation.run.episode.run_task` (which records the trajectory), ``riskmpc
bench`` (which times ``act``), the policy evaluation injected into RL training
(:func:`~riskmpc.evaluation.run.policy_episodes.evaluate_episodes`) and the scripts in
``benchmarks/``. What a caller needs beyond the loop, it gets from an *observer*: a
callable given every :class:`Step` right after ``env.step`` (before the agent acts
again), e.g. to read ``agent.diagnostics()``, check the agent's ambiguity set against the
true theta, or keep the transitions.

It lives in the harness because everything that calls it is the harness or a script on
top of it; ``riskmpc.agents`` must not import the harness (RL training receives an
``evaluate`` callback instead) and ``riskmpc.envs`` knows no agents.

    env = gym.make("riskmpc/HiddenCartPole-v0")
    obs, _ = env.reset(seed=0)
    steps = run_episode(env, make_agent("nominal", model), obs, seed=0,
                        observers=[lambda s: print(s.index, s.info["stage_cost"])])
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskmpc.agents.base import Agent
from riskmpc.agents.diagnostics import AgentTraits, Diagnostics


class Step(NamedTuple):
    """One control step ``k`` of an episode, as an observer sees it (a named tuple: made
    every step, it must be cheap).

    Attributes:
        index: k, from 0.
        observation: ``(4,)`` x_k, what the agent acted on [m, m/s, rad, rad/s].
        action: what ``agent.act`` returned (``(1,)`` force [N] for an :class:`Agent`).
        next_observation: ``(4,)`` x_{k+1} returned by ``env.step``.
        reward, terminated, truncated, info: the rest of ``env.step``'s return.
        act_time: wall time of ``agent.act`` [s] (``time.perf_counter``).
        act_cpu_time: this thread's CPU time of ``agent.act`` [s] (``time.thread_time``:
            leaves out the time the process waited for a core); NaN unless
            :func:`run_episode` was asked for it (``cpu_time=True``).
        env_time: wall time of ``env.step`` [s].
    """

    index: int  # type: ignore[assignment]  # the field shadows the tuple method
    observation: NDArray[np.float64]
    action: Any
    next_observation: NDArray[np.float64]
    reward: float
    terminated: bool
    truncated: bool
    info: dict[str, Any]
    act_time: float
    act_cpu_time: float
    env_time: float


def _no_clock() -> float:
    return math.nan


#: Called with every :class:`Step`, in order, right after ``env.step``.
StepObserver = Callable[[Step], None]


def run_episode(env: gym.Env, agent: Agent, observation: ArrayLike, *, seed: int | None,
                observers: Iterable[StepObserver] = (), cpu_time: bool = False) -> int:
    """Run ``agent`` on ``env`` from ``observation`` (the env just reset) until the episode
    terminates or is truncated; returns the number of steps.

    Calls ``agent.reset(observation, seed=seed)`` first, then per step ``agent.act``,
    ``env.step`` and each observer. ``cpu_time``: also measure ``act``'s thread CPU time
    (``Step.act_cpu_time``; a few microseconds per step). Exceptions of the agent, the env
    or an observer propagate (the harness turns them into error records).
    """
    observers = tuple(observers)
    wall = time.perf_counter
    cpu = time.thread_time if cpu_time else _no_clock
    obs: Any = observation  # then what env.step returns
    agent.reset(obs, seed=seed)
    k = 0
    while True:
        t0, c0 = wall(), cpu()
        action = agent.act(obs)
        t1, c1 = wall(), cpu()
        nxt, reward, terminated, truncated, info = env.step(action)
        t2 = wall()
        step = Step(k, obs, action, nxt, float(reward), bool(terminated), bool(truncated), info,
                    t1 - t0, c1 - c0, t2 - t1)
        for observe in observers:
            observe(step)
        k += 1
        if terminated or truncated:
            return k
        obs = nxt


class PolicyAgent:
    """A bare policy ``act(state) -> force`` as an :class:`Agent` for :func:`run_episode`
    (no estimator, no diagnostics): a trained network, a fixed forcing, a test's stand-in.

    Args:
        act: state ``(4,)`` -> force [N] (anything ``env.step`` accepts).
        reset: optional ``reset(first_state, seed)`` called at the start of each episode.
    """

    traits: ClassVar[AgentTraits] = AgentTraits()

    def __init__(self, act: Callable[[NDArray[np.float64]], Any],
                 reset: Callable[[NDArray[np.float64], int | None], None] | None = None) -> None:
        self._act, self._reset = act, reset

    def reset(self, observation: ArrayLike, *, seed: int | None = None) -> None:
        if self._reset is not None:
            self._reset(np.asarray(observation), seed)

    def act(self, observation: ArrayLike) -> Any:
        return self._act(np.asarray(observation))

    def diagnostics(self) -> Diagnostics:
        return {}


class Transitions:
    """An observer that keeps every transition ``(x_k (4,), u_k [N] as applied, x_{k+1} (4,))``
    in :attr:`steps` (``u_k`` after the env's clipping: what the plant felt)."""

    def __init__(self) -> None:
        self.steps: list[tuple[NDArray[np.float64], float, NDArray[np.float64]]] = []

    def __call__(self, step: Step) -> None:
        self.steps.append((step.observation, float(step.info["applied_force"]),
                           step.next_observation))
