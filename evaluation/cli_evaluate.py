"""``riskmpc evaluate``: the paired Monte Carlo comparison, with its report."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from riskmpc.evaluation.backends import BACKENDS
from riskmpc.evaluation.interrupts import exit_code, signal_name
from riskmpc.evaluation.logs import LOGGER
from riskmpc.evaluation.presets import PresetError, load_run_config, preset_names
from riskmpc.evaluation.store import StoreError

EXIT_FAILED_EPISODES = 1
EXIT_BAD_INPUT = 2
EXIT_ABORTED = 3
EXIT_CODES = ("exit codes: 0 every episode ran; 1 some episode failed (see report.md); "
              "2 invalid input or an unusable results folder (nothing ran); 3 stopped by an "
              "OS error (a full disk, a folder made read-only): the finished episodes are "
              "kept and --resume completes the run; 130 Ctrl-C (SIGINT), 143 SIGTERM: the "
              "workers are stopped, the finished episodes kept, --resume completes the run")


def _agent_list(text: str) -> list[str]:
    return [a for a in text.replace(",", " ").split() if a]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate", help="run the paired Monte Carlo comparison and write its report",
        allow_abbrev=False,
        description="Run every agent of a preset on the same episodes (same true theta, same "
                    "noise), write one JSON line and one trajectory file per episode as it "
                    "finishes, then the report (summary table, paired tests, figures).",
        epilog=EXIT_CODES)
    p.add_argument("preset", nargs="?", default="default", metavar="PRESET|FILE",
                   help=f"a shipped preset {preset_names()} or a TOML file (default: default)")
    p.add_argument("--agents", type=_agent_list, default=None, metavar="A,B,...",
                   help="agents to run instead of the preset's ('all' = every installed agent)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per agent")
    p.add_argument("--seed", type=int, default=None, help="root seed (>= 0)")
    p.add_argument("--backend", choices=BACKENDS, default="process",
                   help="where episodes run (default: process, a local pool)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes for process/dask (default: number of cores)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="address of a running Dask scheduler (with --backend dask); without "
                        "it a local Dask cluster is started")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="results folder (default: runs/<preset>-<UTC timestamp>)")
    p.add_argument("--resume", action="store_true",
                   help="complete the run in --out: run exactly the missing (agent, episode) "
                        "pairs")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress (a bar on a terminal, a line per tenth of the run in a log)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of an invalid input or OS error (normally one line)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        return _evaluate(args)
    except (PresetError, StoreError, ValueError, OSError) as exc:
        if args.debug:
            raise
        print(f"riskmpc evaluate: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _evaluate(args: argparse.Namespace) -> int:
    from riskmpc.evaluation.report import write_report
    from riskmpc.evaluation.runner import RunAborted, evaluate, os_error_message

    config, warnings = load_run_config(args.preset, agents=args.agents, episodes=args.episodes,
                                       seed=args.seed)
    for warning in warnings:
        LOGGER.warning("warning: %s", warning)
    if args.resume and args.out is None:
        raise PresetError("--resume needs --out DIR (the run to complete)")
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    out = args.out or Path("runs") / f"{config.name}-{stamp}"
    try:
        result = evaluate(config, out, backend=args.backend, workers=args.workers,
                          scheduler=args.scheduler, resume=args.resume,
                          progress=not args.no_progress)
    except RunAborted as exc:
        if args.debug:
            raise
        print(f"riskmpc evaluate: error: {exc}", file=sys.stderr)
        return EXIT_ABORTED
    except KeyboardInterrupt as exc:
        kept = (f"the finished episodes are kept in {out}/: the same command with `--out {out} "
                "--resume` completes the run") if (out / "config.json").exists() else "nothing ran"
        print(f"riskmpc evaluate: interrupted ({signal_name(exc)}); {kept}", file=sys.stderr)
        return exit_code(exc)
    try:
        print(write_report(out, figures=not args.no_figures))
    except OSError as exc:
        if args.debug:
            raise
        print(f"riskmpc evaluate: error: the report could not be written, "
              f"{os_error_message(exc, out)}; the results are complete: `riskmpc report {out}` "
              "writes it", file=sys.stderr)
        return EXIT_ABORTED
    print(f"\n{result.ran} episode(s) run, {result.skipped} already done; results and report "
          f"in {out}/ (report.md)")
    if result.failed_total:
        print(f"riskmpc evaluate: {result.failed_total} episode(s) failed; see "
              f"{out}/report.md and {out}/results.jsonl", file=sys.stderr)
        return EXIT_FAILED_EPISODES
    return 0


def _one_line(exc: Exception) -> str:
    from riskmpc.evaluation.runner import os_error_message

    if isinstance(exc, OSError):
        return os_error_message(exc, None)
    return str(exc)
