"""``riskmpc sweep``: one preset over a grid of one or two preset keys, with maps."""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from riskmpc.evaluation.backends import BACKENDS
from riskmpc.evaluation.cli_evaluate import (EXIT_ABORTED, EXIT_BAD_INPUT, EXIT_CODES,
                                             EXIT_FAILED_EPISODES, _agent_list, _one_line,
                                             add_set_option)
from riskmpc.evaluation.interrupts import exit_code, signal_name
from riskmpc.evaluation.presets import PresetError, preset_names
from riskmpc.evaluation.store import StoreError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sweep", help="run a preset over a grid of preset keys and map the results",
        allow_abbrev=False,
        description="Run every agent of a preset in every cell of a grid over one or two "
                    "preset keys (e.g. the true theta*, env.params.m and env.params.l), on the "
                    "same episode seeds in every cell, into one resumable folder; then write "
                    "sweep.csv (per cell, agent and metric: n, mean, 95%% interval) and "
                    "heatmaps/ (per agent: success, total cost, regret; per learner: the "
                    "paired difference to --reference with Holm-corrected Wilcoxon tests).",
        epilog=EXIT_CODES)
    p.add_argument("preset", nargs="?", default="default", metavar="PRESET|FILE",
                   help=f"a shipped preset {preset_names()} or a TOML file (default: default)")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=LO:HI:N",
                   help="sweep KEY over N evenly spaced values from LO to HI, e.g. "
                        "env.params.m=0.05:0.5:6 (repeatable: at most two swept keys)")
    p.add_argument("--values", action="append", default=[], metavar="KEY=A,B,...",
                   help="sweep KEY over the listed TOML values, e.g. "
                        "agent.risk-averse.level=0.8,0.9,0.99")
    add_set_option(p)
    p.add_argument("--agents", type=_agent_list, default=None, metavar="A,B,...",
                   help="agents to run instead of the preset's")
    p.add_argument("--episodes", type=int, default=None, help="episodes per agent and cell")
    p.add_argument("--seed", type=int, default=None, help="root seed (>= 0), every cell")
    p.add_argument("--reference", default="nominal", metavar="AGENT",
                   help="the agent the learners' difference maps are against (default: nominal)")
    p.add_argument("--backend", choices=BACKENDS, default="process",
                   help="where episodes run (default: process, a local pool)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes for process/dask (default: number of cores)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="address of a running Dask scheduler (with --backend dask)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="sweep folder (default: runs/sweep-<preset>-<UTC timestamp>)")
    p.add_argument("--resume", action="store_true",
                   help="complete the sweep in --out (same command): run exactly the missing "
                        "(cell, agent, episode) triples")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG maps")
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of an invalid input or OS error (normally one line)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        return _sweep(args)
    except (PresetError, StoreError, ValueError, OSError) as exc:
        if args.debug:
            raise
        print(f"riskmpc sweep: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _sweep(args: argparse.Namespace) -> int:
    from riskmpc.evaluation.presets import preset_table
    from riskmpc.evaluation.runner import RunAborted
    from riskmpc.evaluation.sweep import parse_grid, parse_values, plan_sweep, run_sweep
    from riskmpc.evaluation.sweep_report import write_sweep_report

    axes = [parse_grid(g) for g in args.grid] + [parse_values(v) for v in args.values]
    if not axes:
        raise PresetError("give the keys to sweep: --grid KEY=LO:HI:N or --values KEY=A,B,...")
    name, raw = preset_table(args.preset, agents=args.agents, episodes=args.episodes,
                             seed=args.seed, overrides=args.overrides)
    plan, warnings = plan_sweep(name, raw, axes, args.reference)
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    if args.resume and args.out is None:
        raise PresetError("--resume needs --out DIR (the sweep to complete)")
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    out = args.out or Path("runs") / f"sweep-{name}-{stamp}"
    command = shlex.join(["riskmpc", *getattr(args, "argv", [])])
    try:
        result = run_sweep(plan, out, backend=args.backend, workers=args.workers,
                           scheduler=args.scheduler, resume=args.resume,
                           progress=not args.no_progress, command=command)
    except RunAborted as exc:
        if args.debug:
            raise
        print(f"riskmpc sweep: error: {exc}", file=sys.stderr)
        return EXIT_ABORTED
    except KeyboardInterrupt as exc:
        kept = (f"the finished episodes are kept in {out}/: the same command with `--out {out} "
                "--resume` completes the sweep") if (out / "sweep.json").exists() else "nothing ran"
        print(f"riskmpc sweep: interrupted ({signal_name(exc)}); {kept}", file=sys.stderr)
        return exit_code(exc)
    try:
        print(write_sweep_report(out, figures=not args.no_figures))
    except OSError as exc:
        if args.debug:
            raise
        print(f"riskmpc sweep: error: the report could not be written, {_one_line(exc)}; the "
              f"results are complete: `riskmpc report {out}` writes it", file=sys.stderr)
        return EXIT_ABORTED
    print(f"\n{result.ran} episode(s) run, {result.skipped} already done; sweep.csv, sweep.md "
          f"and heatmaps/ in {out}/")
    if result.failed_total:
        print(f"riskmpc sweep: {result.failed_total} episode(s) failed; see the cells' "
              f"results.jsonl in {out}/cells/", file=sys.stderr)
        return EXIT_FAILED_EPISODES
    return 0
