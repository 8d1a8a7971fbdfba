"""One (agent, episode) pair, run in whatever process the backend chose.

:func:`run_task` is the unit of work of every backend. It depends only on its
:class:`Task` (seeds come from the root seed and the episode index), never raises for a
failing agent (the error is returned as the result, also for a ``SystemExit`` or another
``BaseException`` of a plug-in; only a ``KeyboardInterrupt`` in the main process goes
through) and builds a fresh agent per episode, so no state leaks from one episode to the
next; numba-compiled code is compiled once per worker process because the pools keep
their processes. The episode itself runs in the project's one episode loop,
:func:`riskmpc.evaluation.run.rollout.run_episode`, with an observer that records the
trajectory; :func:`start_episode` and :func:`build_task_agent` are how every other caller
(``riskmpc bench``, the benchmark scripts) starts the same episode with the same agent.

A record's ``compile_time`` [s] is what the agent's ``act`` calls spent compiling numba
kernels in that episode (0 once they are compiled, see :mod:`riskmpc.evaluation.run.warmup`);
its trajectory's ``act_time`` leaves it out.

A record's ``ambiguity_set`` is true when the agent's diagnostics carry an
``ambiguity_set`` (the set its planner hedges over, e.g. ``risk-averse``'s A_k): only
then is its ``radius`` an ambiguity radius, and the report draws it.
"""

from __future__ import annotations

import contextlib
import functools
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar, cast

import gymnasium as gym
import numpy as np
from numba.core import event
from numpy.typing import NDArray

import riskmpc.envs  # noqa: F401  (registers the environment in this process)
from riskmpc.agents.base import Agent
from riskmpc.agents.diagnostics import AgentTraits, Diagnostics
from riskmpc.agents.registry import agent_traits, is_interrupt
from riskmpc.envs import ENV_ID, HiddenCartPoleEnv
from riskmpc.evaluation.analysis.metrics import episode_metrics
from riskmpc.evaluation.config.agent_builder import agent_class, build_agent
from riskmpc.evaluation.config.bounded_text import cut, shorten
from riskmpc.evaluation.config.presets import EnvSpec, RunConfig
from riskmpc.evaluation.config.seeding import EpisodeSeeds, draw_theta, episode_seeds
from riskmpc.evaluation.results.trajectory import Trajectory, TrajectoryRecorder
from riskmpc.evaluation.run.rollout import Step, run_episode
from riskmpc.evaluation.run.time_limit import EpisodeTimeout, call_with_limit


@dataclass(frozen=True)
class Task:
    """Everything one episode needs; picklable, small.

    ``agent`` is the run's name of the agent (the record's); ``implementation`` the
    registered name or ``module:Class`` it is built from when that differs (a variant,
    ``[agent.NAME] agent = ...``). ``cell`` names the sweep cell the task belongs to
    (:mod:`riskmpc.evaluation.studies.sweep`); when set it is copied into the record as ``cell``.
    ``timeout`` is the episode's wall-time limit [s] (``--episode-timeout``; None: none):
    an episode over it is recorded as failed, "timed out after N s"
    (:mod:`riskmpc.evaluation.run.time_limit`). ``broken`` is why the agent cannot run
    (:func:`~riskmpc.evaluation.config.agent_builder.check_agents`): the episode is then
    recorded as failed with it, and nothing of the agent is loaded or called.
    """

    agent: str
    episode: int
    seed: int
    max_steps: int
    env: EnvSpec
    agent_config: dict[str, Any] = field(default_factory=dict)
    implementation: str | None = None
    cell: str | None = None
    timeout: float | None = None
    broken: str | None = None

    @property
    def agent_class(self) -> str:
        """The name the agent's class is loaded by."""
        return self.implementation or self.agent


@dataclass
class Outcome:
    """The result of a task: a JSON-able ``record`` and, if it ran, its trajectory."""

    record: dict[str, Any]
    trajectory: Trajectory | None


def iter_tasks(config: RunConfig, keys: Iterable[tuple[str, int]],
               timeout: float | None = None,
               broken: dict[str, str] | None = None) -> Iterator[Task]:
    """Tasks of the ``(agent, episode)`` pairs ``keys`` of ``config``, made one at a time
    (a long run never holds all of them), each limited to ``timeout`` seconds; the agents
    of ``broken`` (agent -> why) are not run (see :class:`Task`)."""
    broken = broken or {}
    for a, e in keys:
        yield Task(agent=a, episode=e, seed=config.seed, max_steps=config.max_steps,
                   env=config.env, agent_config=dict(config.agent_configs.get(a, {})),
                   implementation=config.variants.get(a), timeout=timeout,
                   broken=broken.get(a))


def tasks_for(config: RunConfig, keys: Iterable[tuple[str, int]]) -> list[Task]:
    """Tasks of the ``(agent, episode)`` pairs ``keys`` of ``config``, as a list."""
    return list(iter_tasks(config, keys))


@functools.lru_cache(maxsize=4)
def _make_env(env: EnvSpec, max_steps: int) -> gym.Env:
    # reset(seed=...) restarts every random stream, so one env per process is reused
    return gym.make(ENV_ID, model=env.model(), max_episode_steps=max_steps,
                    disable_env_checker=True, **env.env_kwargs())


def start_episode(task: Task) -> tuple[gym.Env, NDArray[np.float64], NDArray[np.float64],
                                       EpisodeSeeds]:
    """The env of ``task`` reset for its episode (true theta and noise from the root seed
    and the episode index), its first observation ``(4,)``, the true theta ``(2,)``
    [kg, m] and the episode's seeds: what every run of the episode starts from."""
    seeds = episode_seeds(task.seed, task.episode)
    env = _make_env(task.env, task.max_steps)
    cartpole = cast(HiddenCartPoleEnv, env.unwrapped)
    theta = task.env.params if task.env.params is not None else draw_theta(seeds, cartpole.model)
    obs, _ = env.reset(seed=seeds.env, options={"params": theta,
                                                "initial_state": task.env.initial_state})
    return env, obs, cartpole.hidden_params.as_array(), seeds


def build_task_agent(task: Task, model: Any, theta_true: NDArray[np.float64]) -> Agent:
    """A fresh agent of ``task`` (its preset config; the oracle gets ``theta_true`` and
    the env's ``param_schedule``)."""
    return build_agent(agent_class(task.agent_class), model, task.agent_config, theta_true,
                       task.env.param_schedule)


def _start(task: Task) -> tuple[dict[str, Any], gym.Env, np.ndarray, np.ndarray]:
    """The record's fields known before the agent acts, the env reset for the episode,
    its first observation and the true theta."""
    env, obs, theta_true, seeds = start_episode(task)
    record: dict[str, Any] = {"agent": task.agent, "episode": task.episode,
                              "seeds": {"env": seeds.env, "theta": seeds.theta,
                                        "agent": seeds.agent}, "oracle": False,
                              "theta_true": theta_true.tolist(),
                              "theta_in_prior": cast(HiddenCartPoleEnv, env.unwrapped).params_in_prior}
    if task.cell is not None:
        record["cell"] = task.cell
    return record, env, obs, theta_true


def _failed(record: dict[str, Any], error: str, trace: str | None, start: float) -> Outcome:
    record.update(status="error", error=error, traceback=trace, metrics=None,
                  wall_time=time.perf_counter() - start)
    return Outcome(record, None)


def run_task(task: Task) -> Outcome:
    """Run one episode; an exception of the agent becomes an error record."""
    start = time.perf_counter()
    record, env, obs, theta_true = _start(task)
    if task.broken is not None:
        return _failed(record, task.broken, None, start)
    model = cast(HiddenCartPoleEnv, env.unwrapped).model

    def episode() -> tuple[Trajectory, bool, float]:
        record["oracle"] = agent_traits(agent_class(task.agent_class)).requires_true_params
        agent = build_task_agent(task, model, theta_true)
        return _rollout(agent, env, obs, theta_true, record["seeds"]["agent"])

    try:
        traj, record["ambiguity_set"], record["compile_time"] = call_with_limit(episode, task.timeout)
    except EpisodeTimeout as exc:
        return _failed(record, str(exc), None, start)
    except BaseException as exc:  # the agent fails alone, even by SystemExit
        if is_interrupt(exc):
            raise  # Ctrl-C in the main process (serial backend) stops the run
        return _failed(record, shorten(f"{type(exc).__name__}: {exc}", 1000),
                       cut(traceback.format_exc(limit=-8), 4000), start)
    record.update(status="ok", error=None, steps=len(traj.actions),
                  metrics=episode_metrics(traj, model.dt, model, task.max_steps),
                  wall_time=time.perf_counter() - start)
    return Outcome(record, traj)


def failed_outcome(task: Task, error: str) -> Outcome:
    """The error record of ``task`` when it could not run at all (its worker process
    died): the same fields as a failure inside :func:`run_task`, without a traceback.
    ``oracle`` is set as :func:`run_task` sets it, if the agent's class loads here."""
    start = time.perf_counter()
    record, _, _, _ = _start(task)
    try:  # a plug-in's module is loaded here already, or probed first (the registry)
        record["oracle"] = agent_traits(agent_class(task.agent_class)).requires_true_params
    except Exception:  # the class loaded in the worker; here it need not
        pass
    return _failed(record, error, None, start)


class CompileClock(event.Listener):
    """Seconds numba spent compiling (cache misses; loading from the cache is not a
    compile) while installed, outermost compiles only (a kernel compiles its callees
    inside its own compile). ``announce`` is called once, at the first compile."""

    def __init__(self, announce: Callable[[], None] | None = None) -> None:
        self.seconds = 0.0
        self.compiles = 0
        self._depth, self._start = 0, 0.0
        self._announce = announce

    def on_start(self, event: Any) -> None:
        if self._depth == 0:
            self._start = time.perf_counter()
            if self._announce is not None:
                self._announce()
                self._announce = None
        self._depth += 1

    def on_end(self, event: Any) -> None:
        self._depth -= 1
        if self._depth == 0:
            self.seconds += time.perf_counter() - self._start
            self.compiles += 1


@contextlib.contextmanager
def compile_clock(announce: Callable[[], None] | None = None) -> Iterator[CompileClock]:
    """A :class:`CompileClock` installed for the ``with`` block."""
    clock = CompileClock(announce)
    with event.install_listener("numba:compile", clock):
        yield clock


class _CompileTimed:
    """``agent`` with the seconds its last ``act`` spent compiling numba kernels (read off
    ``clock``, a :class:`CompileClock`) in :attr:`compiling`
    (the episode loop never reads ``traits``: the harness read the agent's own)."""

    traits: ClassVar[AgentTraits] = AgentTraits()

    def __init__(self, agent: Agent, clock: CompileClock) -> None:
        self.agent, self.clock, self.compiling = agent, clock, 0.0

    def reset(self, observation: Any, *, seed: int | None = None) -> None:
        self.agent.reset(observation, seed=seed)

    def act(self, observation: Any) -> NDArray[np.float32]:
        before = self.clock.seconds
        action = self.agent.act(observation)
        self.compiling = self.clock.seconds - before
        return action

    def diagnostics(self) -> Diagnostics:
        return self.agent.diagnostics()


class _Recording:
    """The observer of :func:`run_episode` that records the trajectory: the new state,
    the env's info, the agent's diagnostics and the true theta of the step (the env's
    hidden one, which a ``param_schedule`` changes) after every step. ``act_time``
    leaves out what the ``act`` spent compiling kernels (see :mod:`~riskmpc.evaluation.
    warmup`)."""

    def __init__(self, agent: _CompileTimed, env: gym.Env, x0: NDArray[np.float64],
                 theta_true: NDArray[np.float64]) -> None:
        self.agent, self.recorder = agent, TrajectoryRecorder(x0, theta_true)
        self.env = cast(HiddenCartPoleEnv, env.unwrapped)
        self.diagnostics: Diagnostics = {}

    def __call__(self, step: Step) -> None:
        self.diagnostics = self.agent.diagnostics() or {}
        self.recorder.add(state=step.next_observation, info=step.info,
                          diagnostics=self.diagnostics,
                          act_time=max(step.act_time - self.agent.compiling, 0.0),
                          step_time=step.env_time, theta=self.env.hidden_params.as_array())


def _rollout(agent: Agent, env: gym.Env, obs: np.ndarray, theta_true: np.ndarray,
             agent_seed: int) -> tuple[Trajectory, bool, float]:
    """The episode's trajectory, whether the agent reports an ambiguity set, and the
    seconds its ``act`` calls spent compiling kernels."""
    with compile_clock() as clock:
        timed = _CompileTimed(agent, clock)
        recording = _Recording(timed, env, obs, theta_true)
        run_episode(env, timed, obs, seed=agent_seed, observers=[recording])
    cartpole = cast(HiddenCartPoleEnv, env.unwrapped)
    theta_final = cartpole.hidden_params.as_array()  # differs with a param_schedule
    region = recording.diagnostics.get("credible_region")
    covered = None if region is None else bool(region.contains(theta_final))
    return (recording.recorder.finish(covered, theta_final),
            "ambiguity_set" in recording.diagnostics, clock.seconds)
