"""Speed of the package: one control step per agent and preset, and env steps/s.

A control step is one ``agent.act(obs)`` (filter update + ambiguity set + solve), timed
in closed loop on ``riskmpc/HiddenCartPole-v0`` on the episodes of a preset (its plant,
its seeds, its agent configs), after one untimed warm-up episode that compiles the numba
kernels. Wall time is ``time.perf_counter``; CPU time is this thread's
``time.thread_time`` (what the step costs when the machine is shared: it leaves out the
time the process waits for a core). The env figure compares our RK4 cart-pole with
Gymnasium's Euler ``CartPole-v1`` in the same run; the vector-env figure compares our
native vector env (``gym.make_vec``) with 8 single envs stepped in a loop, Gymnasium's
``SyncVectorEnv`` of them and ``CartPole-v1``'s native vector env, alternated in one run.

    from riskmpc.evaluation.run.bench import bench_agents, env_throughput
    rows, skipped = bench_agents(["default", "paper"], ["nominal", "risk-averse"], episodes=3)
"""

from __future__ import annotations

import dataclasses
import os
import platform
import time
from typing import Any, cast

import gymnasium as gym
import numpy as np

import riskmpc.envs  # noqa: F401  (registers the environment)
from riskmpc.agents.registry import AgentLoadError, DuplicateAgentError, UnknownAgentError, load_agent_class
from riskmpc.envs import ENV_ID, HiddenCartPoleEnv
from riskmpc.evaluation.config.presets import RunConfig, load_run_config
from riskmpc.evaluation.run.episode import Task, build_task_agent, start_episode, tasks_for
from riskmpc.evaluation.run.rollout import run_episode

#: Quantiles of the step time reported per agent, as (JSON key suffix, percentile).
QUANTILES = (("median", 50.0), ("p95", 95.0), ("p99", 99.0), ("max", 100.0))


def machine() -> dict[str, Any]:
    """Processor, cores, Python and the 1/5/15-minute load average of this machine."""
    return {"processor": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "python": platform.python_version(), "load_average": list(os.getloadavg())}


def timed_episode(task: Task) -> np.ndarray:
    """Per-step times of ``agent.act`` in one episode of ``task``: ``(steps, 2)`` [s],
    wall clock and thread CPU time. The episode (seeds, true theta, the agent as built,
    the oracle's ``params``) is the harness's
    (:func:`~riskmpc.evaluation.run.episode.run_task`), run by the same loop."""
    env, obs, theta_true, seeds = start_episode(task)
    agent = build_task_agent(task, cast(HiddenCartPoleEnv, env.unwrapped).model, theta_true)
    times: list[tuple[float, float]] = []
    run_episode(env, agent, obs, seed=seeds.agent, cpu_time=True,
                observers=[lambda step: times.append((step.act_time, step.act_cpu_time))])
    return np.array(times)


def step_times(config: RunConfig, agent: str, episodes: int,
               overrides: dict[str, Any] | None = None) -> np.ndarray:
    """Step times ``(episodes * steps, 2)`` [s] (wall, CPU) of ``agent`` on episodes
    ``0 .. episodes-1`` of ``config``, with its preset config updated by ``overrides``,
    after one untimed warm-up episode (index ``episodes``: numba compiles on first use)."""
    tasks = [dataclasses.replace(t, agent_config={**t.agent_config, **(overrides or {})})
             for t in tasks_for(config, [(agent, e) for e in range(episodes + 1)])]
    timed_episode(tasks[-1])
    return np.concatenate([timed_episode(t) for t in tasks[:-1]])


def step_stats(wall: np.ndarray, dt: float, cpu: np.ndarray | None = None) -> dict[str, float]:
    """Quantiles of the step wall times ``wall`` ``(steps,)`` [s] in ms, the real-time
    factor ``dt / median step`` (``dt`` [s]) and, given ``cpu`` ``(steps,)`` [s], its median."""
    ms = np.asarray(wall) * 1e3
    out = {f"wall_ms_{key}": float(np.percentile(ms, q)) for key, q in QUANTILES}
    if cpu is not None:
        out["cpu_ms_median"] = float(np.median(cpu) * 1e3)
    out["real_time_factor"] = float(dt * 1e3 / np.median(ms))
    out["steps"] = int(len(ms))
    return out


def select_agents(config: RunConfig, agents: list[str] | None) -> tuple[list[str], list[str]]:
    """``(agents to time, names skipped: not installed or failing to import)``: ``agents``
    (default: the preset's own list, which leaves out benchmark peers) of ``config``."""
    wanted = list(config.agents) if agents is None else list(agents)
    usable = []
    for name in wanted:
        try:
            load_agent_class(name)
        except (UnknownAgentError, AgentLoadError, DuplicateAgentError):
            continue
        usable.append(name)
    return usable, [a for a in wanted if a not in usable]


def bench_agents(presets: list[str], agents: list[str] | None, episodes: int,
                 max_steps: int | None = None) -> tuple[dict[str, dict[str, dict]], list[str]]:
    """``({preset: {agent: step_stats}}, skipped agents)`` over ``episodes`` episodes
    per agent (``max_steps`` overrides the preset's episode length)."""
    rows: dict[str, dict[str, dict]] = {}
    skipped: list[str] = []
    for preset in presets:
        config, _ = load_run_config(preset)
        if max_steps is not None:
            config = dataclasses.replace(config, max_steps=max_steps)
        names, missing = select_agents(config, agents)
        skipped += [a for a in missing if a not in skipped]
        config = dataclasses.replace(config, agents=tuple(names))
        dt = config.env.model().dt
        rows[preset] = {}
        for a in names:
            times = step_times(config, a, episodes)
            rows[preset][a] = step_stats(times[:, 0], dt, times[:, 1])
    return rows, skipped


def steps_per_second(env: gym.Env, actions: list[Any], repeats: int) -> float:
    """Median over ``repeats`` runs of env steps per second [1/s] over ``actions``
    (the env is reset whenever an episode ends)."""
    rates = []
    for r in range(repeats):
        env.reset(seed=r)
        start = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        rates.append(len(actions) / (time.perf_counter() - start))
    return float(np.median(rates))


def env_throughput(steps: int = 20000, repeats: int = 7, seed: int = 0) -> dict[str, dict]:
    """Steps/s of ``riskmpc/HiddenCartPole-v0`` and ``CartPole-v1`` and their ratio, through
    ``gym.make`` (with its wrappers) and unwrapped: ``{label: {riskmpc_steps_per_s,
    cartpole_v1_steps_per_s, ratio}}``; random actions (uniform force in [-10, 10] N
    against random pushes left/right)."""
    rng = np.random.default_rng(seed)
    ours = [np.array([u], dtype=np.float32) for u in rng.uniform(-10, 10, steps)]
    theirs = [int(a) for a in rng.integers(0, 2, steps)]
    rows = {}
    for label, wrap in (("gym.make", lambda e: e), ("unwrapped", lambda e: e.unwrapped)):
        a = steps_per_second(wrap(gym.make(ENV_ID)), ours, repeats)
        b = steps_per_second(wrap(gym.make("CartPole-v1")), theirs, repeats)
        rows[label] = {"riskmpc_steps_per_s": a, "cartpole_v1_steps_per_s": b, "ratio": a / b}
    return rows


#: Labels of :func:`vector_throughput`'s rows, by kind.
VECTOR, SINGLES, SYNC, CARTPOLE = ("riskmpc vector N={n}", "riskmpc {n} single envs, loop",
                                   "riskmpc SyncVectorEnv N={n}", "CartPole-v1 vector N={n}")


def vector_throughput(steps: int = 20000, repeats: int = 7, seed: int = 0,
                      sizes: tuple[int, ...] = (8, 64), singles: int = 8) -> dict[str, Any]:
    """Env steps/s (transitions of all envs together) of ``riskmpc/HiddenCartPole-v0``'s
    native vector env at each of ``sizes``, of ``singles`` single envs (``gym.make``)
    stepped in a Python loop, of ``SyncVectorEnv`` over as many, and of ``CartPole-v1``'s
    native vector env with as many: ``{"steps_per_s": {label: median}, "ratios": {label:
    median over the runs of the run's rate / the single envs' rate}, ...}``.

    Each timed run makes ``steps`` env steps (random forces / pushes, the same for every
    run); the variants are alternated within each of the ``repeats`` rounds, after one
    untimed warm-up round (numba loads or compiles the kernel), so that a change of load
    reaches them alike. Episodes end and autoreset as they do (100 steps; CartPole-v1 when
    it falls)."""
    rng = np.random.default_rng(seed)
    runs: dict[str, Any] = {}
    envs: list[Any] = []  # closed at the end

    def made(env: Any) -> Any:
        envs.append(env)
        return env

    for n in sizes:
        runs[VECTOR.format(n=n)] = _batched(
            made(gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point")),
            rng.uniform(-10, 10, (max(1, steps // n), n, 1)).astype(np.float32))
    forces = rng.uniform(-10, 10, (max(1, steps // singles), singles, 1)).astype(np.float32)
    runs[SINGLES.format(n=singles)] = _looped([made(gym.make(ENV_ID)) for _ in range(singles)],
                                              forces)
    runs[SYNC.format(n=singles)] = _batched(
        made(gym.make_vec(ENV_ID, num_envs=singles, vectorization_mode="sync")), forces)
    runs[CARTPOLE.format(n=singles)] = _batched(
        made(gym.make_vec("CartPole-v1", num_envs=singles, vectorization_mode="vector_entry_point")),
        rng.integers(0, 2, (max(1, steps // singles), singles)))
    try:
        for run in runs.values():
            run(0, 2)  # warm-up
        rates: dict[str, list[float]] = {label: [] for label in runs}
        for r in range(repeats):
            for label, run in runs.items():
                rates[label].append(run(r, None))
    finally:
        for env in envs:
            env.close()
    base = np.array(rates[SINGLES.format(n=singles)])
    return {"env_steps_per_run": steps, "repeats": repeats, "singles": singles,
            "steps_per_s": {k: float(np.median(v)) for k, v in rates.items()},
            "ratios": {k: float(np.median(np.array(v) / base)) for k, v in rates.items()}}


def _batched(env: Any, actions: np.ndarray):
    """A timed run of a vector env over ``actions (steps, n, ...)``: env steps/s."""
    def run(seed: int, limit: int | None) -> float:
        env.reset(seed=seed)
        batch = actions[:limit]
        start = time.perf_counter()
        for a in batch:
            env.step(a)
        return batch.shape[0] * batch.shape[1] / (time.perf_counter() - start)
    return run


def _looped(envs: list[gym.Env], actions: np.ndarray):
    """A timed run of single envs stepped one after the other, each reset when its episode
    ends: env steps/s."""
    def run(seed: int, limit: int | None) -> float:
        for i, env in enumerate(envs):
            env.reset(seed=seed + i)
        batch = actions[:limit]
        start = time.perf_counter()
        for a in batch:
            for env, ai in zip(envs, a, strict=False):
                _, _, terminated, truncated, _ = env.step(ai)
                if terminated or truncated:
                    env.reset()
        return batch.shape[0] * batch.shape[1] / (time.perf_counter() - start)
    return run


def vector_table(figures: dict[str, Any]) -> str:
    """The figures of :func:`vector_throughput` as a text table."""
    lines = [f"{'':34s} {'env steps/s':>14s} {'vs ' + str(figures['singles']) + ' singles':>18s}"]
    for label, rate in figures["steps_per_s"].items():
        lines.append(f"{label:34s} {rate:12,.0f}/s {figures['ratios'][label]:17.2f}x")
    return "\n".join(lines)


def agent_table(rows: dict[str, dict[str, dict]]) -> str:
    """The per-(preset, agent) step times of :func:`bench_agents` as a text table."""
    lines = [f"{'preset':8s} {'agent':18s} {'median ms':>9s} {'p95 ms':>8s} {'p99 ms':>8s} "
             f"{'max ms':>8s} {'cpu med ms':>10s} {'dt/step':>8s} {'steps':>6s}"]
    for preset, agents in rows.items():
        for name, s in agents.items():
            lines.append(f"{preset:8s} {name:18s} {s['wall_ms_median']:9.2f} {s['wall_ms_p95']:8.2f} "
                         f"{s['wall_ms_p99']:8.2f} {s['wall_ms_max']:8.2f} {s['cpu_ms_median']:10.2f} "
                         f"{s['real_time_factor']:8.2f} {s['steps']:6d}")
    return "\n".join(lines)


def env_table(rows: dict[str, dict]) -> str:
    """The figures of :func:`env_throughput` as a text table."""
    lines = [f"{'':10s} {'HiddenCartPole-v0':>18s} {'CartPole-v1':>12s} {'ratio':>6s}"]
    for label, row in rows.items():
        lines.append(f"{label:10s} {row['riskmpc_steps_per_s']:16,.0f}/s "
                     f"{row['cartpole_v1_steps_per_s']:10,.0f}/s {row['ratio']:6.2f}")
    return "\n".join(lines)
