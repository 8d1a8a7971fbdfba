"""Env steps/s of riskmpc/HiddenCartPole-v0 (RK4) against Gymnasium's CartPole-v1 (Euler).

Both are measured in the same run, single process, through ``gym.make`` (with its
wrappers) and unwrapped; each figure is the median of ``--repeats`` timed runs.

    python benchmarks/bench_env.py [--steps 20000] [--repeats 7] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import gymnasium as gym
import numpy as np

import riskmpc.envs


def steps_per_second(env: gym.Env, actions: list, repeats: int) -> float:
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", help="also write the figures to this JSON file")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    ours = [np.array([u], dtype=np.float32) for u in rng.uniform(-10, 10, args.steps)]
    theirs = [int(a) for a in rng.integers(0, 2, args.steps)]
    rows = {}
    for label, wrap in (("gym.make", lambda e: e), ("unwrapped", lambda e: e.unwrapped)):
        a = steps_per_second(wrap(gym.make("riskmpc/HiddenCartPole-v0")), ours, args.repeats)
        b = steps_per_second(wrap(gym.make("CartPole-v1")), theirs, args.repeats)
        rows[label] = {"riskmpc_steps_per_s": a, "cartpole_v1_steps_per_s": b, "ratio": a / b}
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    print(f"{'':10s} {'HiddenCartPole-v0':>18s} {'CartPole-v1':>12s} {'ratio':>6s}")
    for label, row in rows.items():
        print(f"{label:10s} {row['riskmpc_steps_per_s']:15,.0f}/s {row['cartpole_v1_steps_per_s']:10,.0f}/s "
              f"{row['ratio']:6.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()
