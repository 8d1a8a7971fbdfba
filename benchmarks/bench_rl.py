"""Inference time per step of the ``sac`` agent (target: <= 0.5 ms), one torch thread.

    python benchmarks/bench_rl.py [--path MODEL.zip] [--calls 2000] [--repeats 7]

Prints the median over repeats of the mean time per ``act`` call, next to two baselines
measured in the same run: SB3's own ``policy.predict`` on the same weights, and the
``random`` agent (the floor of the Agent plumbing).
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np

import riskmpc.envs
from riskmpc.agents import make_agent
from riskmpc.agents.rl.features import policy_features
from riskmpc.agents.rl.policy_archive import build_sac_policy, force_space, read_policy_state
from riskmpc.evaluation.run.rollout import run_episode


def per_call_ms(fn: Callable[[np.ndarray], object], states: np.ndarray, repeats: int) -> float:
    """Median over ``repeats`` of the mean wall time [ms] of ``fn(x)`` over ``states (n, 4)``."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for x in states:
            fn(x)
        times.append((time.perf_counter() - start) / len(states) * 1e3)
    return float(np.median(times))


def visited_states(n: int) -> np.ndarray:
    """``(n, 4)`` states from closed-loop episodes of the shipped policy (realistic inputs)."""
    agent, env = make_agent("sac", riskmpc.envs.CartPoleModel()), gym.make(riskmpc.envs.ENV_ID)
    out: list[np.ndarray] = []
    seed = 0
    while len(out) < n:
        obs, _ = env.reset(seed=seed)
        run_episode(env, agent, obs, seed=None,
                    observers=[lambda step: out.append(step.observation)])
        seed += 1
    return np.array(out[:n])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--path", default=None, help="SB3 .zip (default: the shipped policy)")
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    model = riskmpc.envs.CartPoleModel()
    states = visited_states(args.calls)
    sac = make_agent("sac", model, path=args.path)
    sac.reset(states[0])
    policy = build_sac_policy(read_policy_state(sac.policy_path), force_space(model.force_bound))
    rand = make_agent("random", model)
    rand.reset(states[0], seed=0)
    rows = [("sac agent act()", per_call_ms(sac.act, states, args.repeats)),
            ("SB3 policy.predict (same weights)",
             per_call_ms(lambda x: policy.predict(policy_features(x), deterministic=True),
                         states, args.repeats)),
            ("random agent act()", per_call_ms(rand.act, states, args.repeats))]
    base = rows[0][1]
    print(f"{args.calls} calls x {args.repeats} repeats, torch threads = 1, policy {sac.policy_path}")
    for name, ms in rows:
        print(f"  {name:36s} {ms * 1e3:8.1f} us/step   (sac / this = {base / ms:5.2f})")
    print(f"  target <= 500 us/step: {'met' if base <= 0.5 else 'NOT met'}")


if __name__ == "__main__":
    main()
