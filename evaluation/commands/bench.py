"""``riskmpc bench``: control-step times per agent and preset, and env steps/s."""

from __future__ import annotations

import argparse
import json
import os
import sys

from riskmpc.evaluation.commands.evaluate import EXIT_BAD_INPUT
from riskmpc.evaluation.commands.options import agent_list as _agent_list
from riskmpc.evaluation.config.presets import PresetError, preset_names


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "bench", help="time one control step per agent and preset, and env steps/s",
        allow_abbrev=False,
        description="Time agent.act (filter update + ambiguity set + solve) in closed loop on "
                    "the episodes of each preset (after one untimed warm-up episode per agent), "
                    "and the env's steps/s against Gymnasium's CartPole-v1 in the same run, and "
                    "the native vector env's against 8 single envs in a loop, SyncVectorEnv and "
                    "CartPole-v1's vector env.")
    p.add_argument("--presets", type=_agent_list, default=["default", "paper"], metavar="P,Q,...",
                   help=f"presets {preset_names()} or TOML files (default: default,paper)")
    p.add_argument("--agents", type=_agent_list, default=None, metavar="A,B,...",
                   help="agents to time (default: each preset's own; benchmark peers such as "
                        "risk-averse-ipopt only when named); agents not installed or failing "
                        "to import are skipped")
    p.add_argument("--episodes", type=int, default=3, help="timed episodes per agent (default 3)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="steps per episode instead of the preset's")
    p.add_argument("--env-steps", type=int, default=20000,
                   help="env steps per timed run of the env benchmark (default 20000)")
    p.add_argument("--env-repeats", type=int, default=7,
                   help="timed runs of the env benchmark; the median is reported (default 7)")
    p.add_argument("--no-env", action="store_true", help="skip the env benchmarks (single and vector)")
    p.add_argument("--no-vector", action="store_true", help="skip the vector-env benchmark")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from riskmpc.evaluation.run.bench import (
        agent_table,
        bench_agents,
        env_table,
        env_throughput,
        machine,
        vector_table,
        vector_throughput,
    )

    for name, value in (("--episodes", args.episodes), ("--max-steps", args.max_steps or 1),
                        ("--env-steps", args.env_steps), ("--env-repeats", args.env_repeats)):
        if value < 1:
            print(f"riskmpc bench: error: {name} must be >= 1, got {value}", file=sys.stderr)
            return EXIT_BAD_INPUT
    try:
        agents, skipped = bench_agents(args.presets, args.agents, args.episodes, args.max_steps)
    except PresetError as exc:
        print(f"riskmpc bench: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    info = machine()
    print(f"machine: {info['processor']}, {info['cores']} cores, Python {info['python']}, load "
          f"average {' '.join(f'{x:.2f}' for x in info['load_average'])}")
    print(f"one control step (agent.act), {args.episodes} episode(s) per agent after a warm-up:")
    print(agent_table(agents))
    if skipped:
        print(f"skipped (not installed or not loadable): {', '.join(skipped)}")
    out = {"machine": info, "episodes": args.episodes, "agents": agents, "skipped": skipped}
    if not args.no_env:
        out["env"] = env_throughput(args.env_steps, args.env_repeats)
        print(f"\nenv steps/s (median of {args.env_repeats} runs of {args.env_steps} steps):")
        print(env_table(out["env"]))
    if not (args.no_env or args.no_vector):
        out["vector_env"] = vector_throughput(args.env_steps, args.env_repeats)
        print(f"\nvector env, env steps/s of all envs (median of {args.env_repeats} alternated runs "
              f"of {args.env_steps} env steps; ratio: median of the runs' ratios):")
        print(vector_table(out["vector_env"]))
        print(f"load average now {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=1)
        print(f"saved {args.json}")
    return 0
