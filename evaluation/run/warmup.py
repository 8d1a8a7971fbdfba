"""Compiling the numba kernels before the timed episodes, and saying so.

The kernels are compiled once per install (numba's disk cache), on the first run (its
duration: docs/performance.md). That run prints one line on stderr with its time,
``riskmpc: compiling kernels (first run only)... done in X s``, and keeps the compile out
of every recorded ``act_time``, two ways:

- :func:`warm_up` runs each of riskmpc's own agents of the run (its config, the run's env) for
  :data:`WARMUP_STEPS` untimed, discarded steps before the first episode, or for a whole
  episode when they compile: in the process backend's fork server (so every worker
  forked from it inherits the compiled kernels, and they are compiled once, not once per
  worker) and in this process for the serial backend
  (:func:`riskmpc.evaluation.run.runner.evaluate`).
- :class:`~riskmpc.evaluation.run.episode.CompileClock` measures numba's compiles: an
  episode subtracts what an ``act`` spent compiling from that step's ``act_time`` (a kernel
  the warm-up did not reach, or a Dask worker, which is not warmed up) and records the
  episode's total as the record's ``compile_time`` [s] (:mod:`riskmpc.evaluation.run.episode`).

The fork server imports this module at its start. If :data:`VARIABLE` is set, it names
the agents of the run (comma-separated); their classes are loaded here (importing their
modules once, not in every worker), the tasks of :data:`TASKS_VARIABLE` are warmed up,
and every worker forked afterwards inherits them. An agent that fails to load or to act is
skipped: it fails in its own episodes, with its error recorded.

:func:`warm_kernels` compiles every kernel riskmpc registers (:data:`riskmpc.jit.KERNELS`):
the agents of the default and the track preset through :func:`warm_up`, the vector env by
stepping it (the test
session runs it once, into its numba cache: ``tests/conftest.py``).
"""

from __future__ import annotations

import base64
import contextlib
import importlib
import os
import pickle
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from riskmpc import jit
from riskmpc.agents.base import Agent
from riskmpc.agents.registry import agent_target, is_builtin
from riskmpc.envs.vector import HiddenCartPoleVectorEnv
from riskmpc.evaluation.config.agent_builder import agent_class
from riskmpc.evaluation.config.presets import load_run_config
from riskmpc.evaluation.run.episode import (
    CompileClock,
    Task,
    build_task_agent,
    compile_clock,
    start_episode,
    tasks_for,
)
from riskmpc.evaluation.run.rollout import Step, run_episode

VARIABLE = "RISKMPC_PRELOAD_AGENTS"
#: the tasks to warm up (:func:`encode_tasks`), one per agent of the run
TASKS_VARIABLE = "RISKMPC_WARMUP_TASKS"
#: set (to anything) to warm up without the stderr line (``riskmpc -q``, ``--no-progress``)
QUIET_VARIABLE = "RISKMPC_WARMUP_QUIET"
#: untimed steps per agent before the first episode when they compile nothing (the kernels
#: are in numba's cache: the first ``act`` plans, the second updates the estimator, the
#: third shrinks its set); when they compile, the whole episode runs, so that the kernels of
#: later phases (the catch near upright, resampling) compile here too
WARMUP_STEPS = 3
NOTICE = "riskmpc: compiling kernels (first run only)..."


@contextlib.contextmanager
def compile_notice(quiet: bool = False) -> Iterator[CompileClock]:
    """:func:`compile_clock` that writes :data:`NOTICE` on stderr at the first compile and
    ``" done in X s"`` (the wall time from there) at the end of the block: one line, and
    none when nothing compiled or ``quiet``."""
    started: list[float] = []

    def announce() -> None:
        started.append(time.perf_counter())
        if not quiet:
            sys.stderr.write(NOTICE)
            sys.stderr.flush()

    with compile_clock(announce) as clock:
        try:
            yield clock
        finally:
            if started and not quiet:
                sys.stderr.write(f" done in {time.perf_counter() - started[0]:.1f} s\n")
                sys.stderr.flush()


class _Enough(Exception):
    """Ends a warm-up episode once its steps compile nothing more."""


def _each_agent(tasks: list[Task], use: Callable[[Any, Any, Agent], None]) -> None:
    """``use(env, observation, agent)`` for each task whose agent class is riskmpc's
    own (:func:`~riskmpc.agents.registry.is_builtin`: a plug-in's code runs only in its
    episodes), with the task's env at its episode's start and the agent built; an agent
    that fails, and every exception out of ``use``, even SystemExit, is skipped (the agent
    fails in its own episodes)."""
    for task in tasks:
        try:
            if not is_builtin(agent_target(task.agent_class)):
                continue
            env, obs, theta, _ = start_episode(task)
            use(env, obs, build_task_agent(task, env.unwrapped.model, theta))  # type: ignore[attr-defined]
        except BaseException:
            continue


def warm_up(tasks: list[Task], quiet: bool = False) -> None:
    """Run the agent of each task (the run's config and env, its episode's start) in the
    episode loop for :data:`WARMUP_STEPS` steps, or a whole episode when they compile,
    untimed and discarded, inside :func:`compile_notice`, riskmpc's own agents only
    (:func:`_each_agent`)."""
    with compile_notice(quiet) as clock:
        def episode(env: Any, obs: Any, agent: Agent) -> None:
            before = clock.compiles

            def enough(step: Step) -> None:
                agent.diagnostics()  # as the recorder reads them (credible regions, ...)
                if step.index + 1 >= WARMUP_STEPS and clock.compiles == before:
                    raise _Enough

            run_episode(env, agent, obs, seed=0, observers=[enough])

        _each_agent(tasks, episode)


#: The modules that define kernels with :func:`riskmpc.jit.jit` (``tests/test_jit.py``
#: checks the list against the sources).
KERNEL_MODULES = ("riskmpc.envs.dynamics", "riskmpc.envs.vector", "riskmpc.agents.estimation.kernels",
                  "riskmpc.agents.estimation.regions", "riskmpc.agents.mpc.kernels",
                  "riskmpc.agents.mpc.aggregation", "riskmpc.agents.mpc.lbfgsb",
                  "riskmpc.agents.mpc.lqr", "riskmpc.agents.rl.actors", "riskmpc.trig")
#: the runs :func:`warm_kernels` warms up: ``(preset, agents or None for the preset's,
#: --set overrides)``; the second reaches the kernels of the track constraint's scenarios
WARM_KERNEL_RUNS: tuple[tuple[str, list[str] | None, list[str]], ...] = (
    ("default", None, []),
    ("track", ["risk-averse"], ["agent.risk-averse.constraint_scenarios=2"]))
#: the steps of :func:`warm_kernels`' episodes: the swing-up and the catch near upright
WARM_KERNEL_STEPS = 40


def _warm_estimators(tasks: list[Task], quiet: bool) -> None:
    """Step the estimator of each task's agent (an MPC agent's ``estimator``; others have
    none) through :data:`WARM_KERNEL_STEPS` transitions of its episode under random
    forces, with its regions and diagnostics: its kernels compile without the planner's."""
    def estimate(env: Any, obs: Any, agent: Agent) -> None:
        estimator = getattr(agent, "estimator", None)
        if estimator is None:
            return
        rng = np.random.default_rng(0)
        estimator.reset(rng)
        estimator.step(None)
        space = env.action_space
        for _ in range(WARM_KERNEL_STEPS):
            force = rng.uniform(space.low, space.high).astype(space.dtype)
            nxt, *_ = env.step(force)
            estimator.step((obs, float(force[0]), nxt))
            estimator.credible_region()
            estimator.diagnostics()
            obs = nxt

    with compile_notice(quiet):
        _each_agent(tasks, estimate)


def warm_kernels(quiet: bool = True, estimators_first: bool = False) -> list[str]:
    """Compile (or load from numba's cache) every kernel of :data:`KERNEL_MODULES` in this
    process: :func:`warm_up` runs the agents of :data:`WARM_KERNEL_RUNS` for episodes of
    :data:`WARM_KERNEL_STEPS` steps, and a 2-env vector env takes 2 steps. Returns
    :func:`riskmpc.jit.uncompiled`, the kernels not reached. Only a compile registers a
    kernel's callees: with a warm cache the kernels called only by other kernels, and those
    the first steps do not reach, are listed too.

    ``estimators_first``: the vector env first, then the agents' estimators alone
    (:func:`_warm_estimators`), then the agents in reverse order: the same kernels in an
    order that starts far from the planner's, for a second process that compiles into
    the same cache at once under a cross-process lock per kernel (the test session's
    warm-up: ``tests/numba_warm_up.py``)."""
    for module in KERNEL_MODULES:
        importlib.import_module(module)
    tasks: list[Task] = []
    for preset, agents, overrides in WARM_KERNEL_RUNS:
        config, _ = load_run_config(preset, agents=agents,
                                    overrides=[*overrides, f"max_steps={WARM_KERNEL_STEPS}"])
        tasks += tasks_for(config, [(a, 0) for a in config.agents])

    def vector_env() -> None:
        env = HiddenCartPoleVectorEnv(num_envs=2, max_episode_steps=WARM_KERNEL_STEPS)
        env.reset(seed=0)
        for _ in range(2):
            env.step(np.zeros(2))

    if estimators_first:
        vector_env()
        _warm_estimators(tasks, quiet)
        warm_up(tasks[::-1], quiet)
    else:
        warm_up(tasks, quiet)
        vector_env()
    return jit.uncompiled()


def encode_tasks(tasks: list[Task]) -> str:
    """``tasks`` as the value of :data:`TASKS_VARIABLE` (pickled: this process's own data,
    handed to the fork server it starts)."""
    return base64.b64encode(pickle.dumps(tasks)).decode()


def preload(names: list[str]) -> None:
    """Load riskmpc's own agent classes of ``names`` and warm up the tasks of
    :data:`TASKS_VARIABLE`, ignoring every failure. A plug-in is left to the workers, where
    an import that ends its process costs only that worker."""
    for name in names:
        try:
            if is_builtin(agent_target(name)):
                agent_class(name)  # cached for the episodes of every worker forked later
        except BaseException:  # even SystemExit or KeyboardInterrupt: the server must live
            pass
    encoded = os.environ.pop(TASKS_VARIABLE, None)
    quiet = os.environ.pop(QUIET_VARIABLE, None) is not None
    try:
        tasks = [] if encoded is None else pickle.loads(base64.b64decode(encoded))
    except Exception:
        tasks = []
    warm_up(tasks, quiet)


if VARIABLE in os.environ:  # imported by the fork server as a preload module
    preload([n for n in os.environ.pop(VARIABLE).split(",") if n])
