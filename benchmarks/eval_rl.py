"""The shipped SAC policy's metrics over 50 episodes with theta drawn from the prior.

    python benchmarks/eval_rl.py [--path MODEL.zip] [--episodes 50] [--first-seed 0]

Episode i uses env reset seed ``first-seed + i`` (theta and noise from that seed). Prints
the swing-up success rate (|q - pi| < 0.2 rad over the last 20 states) and mean +- std of
the total cost, tracking error (mean (q - pi)^2) and angle-constraint violations (steps
with |q| > pi). The harness computes the same quantities from its own metrics module.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from riskmpc.agents import make_agent
from riskmpc.envs import CartPoleModel
from riskmpc.evaluation.run.policy_episodes import evaluate_episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--path", default=None, help="SB3 .zip (default: the shipped policy)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--first-seed", type=int, default=0)
    args = parser.parse_args()
    agent = make_agent("sac", CartPoleModel(), path=args.path)
    seeds = range(args.first_seed, args.first_seed + args.episodes)
    m = evaluate_episodes(agent.act, seeds, reset=lambda x, s: agent.reset(x, seed=s))
    print(f"policy {agent.policy_path}, {args.episodes} episodes, seeds {seeds.start}..{seeds.stop - 1}")
    print(f"  swing-up success   {np.mean(m['success']):.2%}")
    for key, unit in (("total_cost", ""), ("tracking_error", " rad^2"), ("violations", " steps")):
        print(f"  {key:18s} {np.mean(m[key]):10.2f} +- {np.std(m[key]):8.2f}{unit}")


if __name__ == "__main__":
    main()
