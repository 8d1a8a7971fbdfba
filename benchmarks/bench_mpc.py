"""Wall time of one control step per MPC agent, and how it grows with N and scenarios.

One control step = filter update + scenarios / ambiguity set + solve (what ``act`` does),
timed in closed loop on ``riskmpc/HiddenCartPole-v0`` from the hanging start, single
process, single-threaded BLAS. Prints median and p99 [ms] per agent at the chosen preset,
then the risk-averse step's median against the horizon N and the scenario count S (with
the ratio to the smallest setting, measured in the same run).

    python benchmarks/bench_mpc.py                      # default preset, all agents
    python benchmarks/bench_mpc.py --preset paper
    python benchmarks/bench_mpc.py --episodes 3 --sweep
"""

from __future__ import annotations

import argparse
import time

from closed_loop import AGENTS, PRESETS  # first: it pins BLAS to one thread before numpy

import gymnasium as gym
import numpy as np

import riskmpc.envs  # noqa: F401  (registers the environment)
from riskmpc.agents import load_agent_class


def step_times(name: str, config: dict, episodes: int, seed: int = 0) -> np.ndarray:
    """Per-step times [s] of ``act`` over ``episodes`` 100-step episodes: ``(steps, 2)``,
    wall clock and CPU time of this thread (the CPU time is what the step costs when the
    machine is shared: it leaves out the time the process waits for a core)."""
    cls = load_agent_class(name)
    env = gym.make("riskmpc/HiddenCartPole-v0")
    times = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode, options={"params": (0.2, 0.5)})
        extra = {"params": (0.2, 0.5)} if name == "oracle" else {}
        agent = cls(env.unwrapped.model, **config, **extra)
        agent.reset(obs, seed=seed + episode)
        for _ in range(100):
            start, cpu = time.perf_counter(), time.thread_time()
            action = agent.act(obs)
            times.append((time.perf_counter() - start, time.thread_time() - cpu))
            obs, *_ = env.step(action)
    return np.array(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="default")
    parser.add_argument("--agents", nargs="+", default=list(AGENTS))
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--sweep", action="store_true", help="also sweep N and S (risk-averse)")
    args = parser.parse_args()
    config = PRESETS[args.preset]
    step_times("oracle", config, 1)  # compile the kernels before timing
    print(f"preset {args.preset} {config}; {args.episodes} x 100 steps per agent; theta* = (0.2, 0.5)")
    print(f"{'agent':12s} {'wall: median ms':>15s} {'p99 ms':>7s} {'max ms':>7s} "
          f"{'cpu: median ms':>14s} {'p99 ms':>7s}")
    for name in args.agents:
        t = step_times(name, config, args.episodes) * 1e3
        wall, cpu = t[:, 0], t[:, 1]
        print(f"{name:12s} {np.median(wall):15.2f} {np.percentile(wall, 99):7.2f} {wall.max():7.2f} "
              f"{np.median(cpu):14.2f} {np.percentile(cpu, 99):7.2f}")
    if not args.sweep:
        return
    for key, values in (("horizon", (5, 10, 15, 20, 30)), ("n_scenarios", (1, 4, 9, 16, 25))):
        print(f"risk-averse step vs {key} (other settings: preset {args.preset})")
        base = None
        for value in values:
            t = step_times("risk-averse", {**config, key: value}, args.episodes) * 1e3
            cpu = np.median(t[:, 1])
            base = base or cpu
            print(f"  {key}={value:3d}  wall median {np.median(t[:, 0]):7.2f} ms  p99 "
                  f"{np.percentile(t[:, 0], 99):7.2f} ms  cpu median {cpu:6.2f} ms  x{cpu / base:5.2f}")


if __name__ == "__main__":
    main()
