"""Env steps/s of riskmpc/HiddenCartPole-v0 (RK4) against Gymnasium's CartPole-v1 (Euler).

Both are measured in the same run, single process, through ``gym.make`` (with its
wrappers) and unwrapped; each figure is the median of ``--repeats`` timed runs. A thin
wrapper of :func:`riskmpc.evaluation.run.bench.env_throughput` (also ``riskmpc bench``).

    python benchmarks/bench_env.py [--steps 20000] [--repeats 7] [--json out.json]
"""

from __future__ import annotations

import argparse
import json

from riskmpc.evaluation.run.bench import env_table, env_throughput, machine


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", help="also write the figures to this JSON file")
    args = parser.parse_args()
    rows = env_throughput(args.steps, args.repeats)
    info = machine()
    print(f"machine: {info['processor']}, python {info['python']}, load average "
          f"{info['load_average'][0]:.2f}")
    print(env_table(rows))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()
