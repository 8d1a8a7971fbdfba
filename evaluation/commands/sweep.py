"""``riskmpc sweep``: one preset over a grid of one or two preset keys, with maps."""

from __future__ import annotations

import argparse
import shlex
import time
from pathlib import Path

from riskmpc.evaluation.commands.evaluate import EXIT_CODES, finish, guarded, run_and_report
from riskmpc.evaluation.commands.options import (
    add_backend_options,
    add_folder_options,
    add_output_flags,
    add_preset_options,
)
from riskmpc.evaluation.config.presets import PresetError
from riskmpc.evaluation.run.logs import LOGGER
from riskmpc.evaluation.studies.sweep import MAX_CELLS, MAX_VALUES


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sweep", help="run a preset over a grid of preset keys and map the results",
        allow_abbrev=False,
        description="Run every agent of a preset in every cell of a grid over one or two "
                    "preset keys (e.g. the true theta*, env.params.m and env.params.l), on the "
                    "same episode seeds in every cell, into one resumable folder; then write "
                    "sweep.csv (per cell, agent and metric: n, mean, 95% interval) and "
                    "heatmaps/ (per agent: success, safe, total cost, cost / oracle; per learner: the "
                    "paired difference to --reference with Holm-corrected Wilcoxon tests).",
        epilog=EXIT_CODES)
    p.add_argument("--grid", action="append", default=[], metavar="KEY=LO:HI:N",
                   help="sweep KEY over N evenly spaced values from LO to HI, e.g. "
                        "env.params.m=0.05:0.5:6 (repeatable: at most two swept keys)")
    p.add_argument("--values", action="append", default=[], metavar="KEY=A,B,...",
                   help="sweep KEY over the listed TOML values, e.g. "
                        "agent.risk-averse.coverage=0.8,0.9,0.99")
    p.add_argument("--max-values", type=int, default=MAX_VALUES, metavar="N",
                   help=f"most values a swept key may have (default: {MAX_VALUES})")
    p.add_argument("--max-cells", type=int, default=MAX_CELLS, metavar="N",
                   help=f"most cells a sweep may have (default: {MAX_CELLS}); both bounds are "
                        "checked before anything is planned")
    add_preset_options(p, "episodes per agent and cell")
    p.add_argument("--reference", default="nominal", metavar="AGENT",
                   help="the agent the learners' difference maps are against (default: nominal)")
    add_backend_options(p)
    add_folder_options(p, "sweep folder", "runs/sweep-<preset>-<UTC timestamp>",
                       "(cell, agent, episode) triples")
    add_output_flags(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    return guarded("sweep", _sweep, args)


def _sweep(args: argparse.Namespace) -> int:
    from riskmpc.evaluation.config.presets import preset_table
    from riskmpc.evaluation.run.backends import call_runner
    from riskmpc.evaluation.studies.sweep import (
        check_sweep_size,
        parse_grid,
        parse_values,
        plan_sweep,
        run_sweep,
    )
    from riskmpc.evaluation.studies.sweep_report import write_sweep_report

    for option in ("max_values", "max_cells"):
        if getattr(args, option) < 1:
            raise PresetError(f"--{option.replace('_', '-')} must be >= 1, got "
                              f"{getattr(args, option)}")
    axes = ([parse_grid(g, args.max_values) for g in args.grid]
            + [parse_values(v, args.max_values) for v in args.values])
    if not axes:
        raise PresetError("give the keys to sweep: --grid KEY=LO:HI:N or --values KEY=A,B,...")
    check_sweep_size(axes, args.max_cells)
    name, raw = preset_table(args.preset, agents=args.agents, episodes=args.episodes,
                             seed=args.seed, overrides=args.overrides)
    plan, warnings = plan_sweep(name, raw, axes, args.reference, args.max_cells)
    for warning in warnings:
        LOGGER.warning("warning: %s", warning)
    if args.resume and args.out is None:
        raise PresetError("--resume needs --out DIR (the sweep to complete)")
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    out = args.out or Path("runs") / f"sweep-{name}-{stamp}"
    command = shlex.join(["riskmpc", *getattr(args, "argv", [])])
    result, code = run_and_report(
        "sweep", "sweep", args, out, "sweep.json",
        lambda: run_sweep(plan, out, backend=args.backend, workers=args.workers,
                          scheduler=args.scheduler, resume=args.resume,
                          progress=not args.no_progress, command=command,
                          connect_timeout=args.connect_timeout,
                          episode_timeout=args.episode_timeout, force=args.force),
        lambda: write_sweep_report(out, figures=not args.no_figures,
                                   run_calls=call_runner(args.backend, args.workers)))
    if code is not None:
        return code
    return finish("sweep", result, f"sweep.csv, sweep.md and heatmaps/ in {out}/",
                  f"the cells' results.jsonl in {out}/cells/")
