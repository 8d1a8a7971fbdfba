"""``riskmpc report DIR``: rebuild the table and figures from saved results."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_CODES = ("exit codes: 0 report written; 2 DIR is no usable results folder (missing, "
              "damaged config.json, a linked results.jsonl, a run and a sweep mixed), "
              "--workers is below 1, or a Python script called it for several processes "
              "outside `if __name__ == \"__main__\":`; 3 an OS "
              "error while reading or writing (a folder made read-only, a full disk), named in "
              "one line")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report", help="rebuild the summary table, paired tests and figures of a results folder",
        description="Read DIR/results.jsonl and the trajectory files of a `riskmpc evaluate` "
                    "run (finished or not) and write summary.md, summary.csv, the PNG figures "
                    "and report.md into DIR; print the summary table. Lines of results.jsonl "
                    "that are no records of the run and trajectories that do not open are "
                    "skipped and listed under Problems in report.md. For a `riskmpc sweep` "
                    "folder: write sweep.csv, sweep.md and heatmaps/ from its cells.",
        epilog=EXIT_CODES)
    p.add_argument("dir", type=Path, metavar="DIR", help="the results folder of a run")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--workers", type=int, default=None,
                   help="processes that draw the figures and compute the claims' stability "
                        "(a sweep: its cells and maps); default: number of cores; the same "
                        "report whatever the number; each holds its own plotting libraries, "
                        "so 1 needs the least memory")
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of an unusable folder or OS error (normally one line)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from riskmpc.evaluation.report.report import write_report
    from riskmpc.evaluation.results.folder_kind import FolderKindError, check_single_kind
    from riskmpc.evaluation.results.store import CONFIG, RESULTS, StoreError
    from riskmpc.evaluation.run.backends import call_runner
    from riskmpc.evaluation.run.runner import os_error_message
    from riskmpc.evaluation.studies.sweep_report import is_sweep, write_sweep_report

    if args.workers is not None and args.workers < 1:
        print(f"riskmpc report: error: --workers must be >= 1, got {args.workers}", file=sys.stderr)
        return 2
    try:
        run_calls = call_runner("process", args.workers)
    except ValueError as exc:  # a script without its main guard
        print(f"riskmpc report: error: {exc}", file=sys.stderr)
        return 2
    try:
        check_single_kind(args.dir)
        sweep = is_sweep(args.dir)
        if sweep:
            table = write_sweep_report(args.dir, figures=not args.no_figures,
                                       run_calls=run_calls)
        else:
            kept = [n for n in ("report.md", "summary.md") if (args.dir / n).exists()]
            if kept and (args.dir / CONFIG).exists() and not (args.dir / RESULTS).exists():
                raise StoreError(f"{args.dir} holds no {RESULTS}: no episode to report, and "
                                 f"its {kept[0]} is left as it is (a folder kept without its "
                                 "results is made again by the command in its command.txt)")
            table = write_report(args.dir, figures=not args.no_figures,
                                 run_calls=run_calls,
                                 warn=lambda note: print(f"warning: {note}", file=sys.stderr))
    except (StoreError, FolderKindError, OSError) as exc:
        if args.debug:
            raise
        message = os_error_message(exc, args.dir) if isinstance(exc, OSError) else str(exc)
        print(f"riskmpc report: error: {message}", file=sys.stderr)
        return 3 if isinstance(exc, OSError) else 2
    print(table)
    print(f"\nreport written to {args.dir}/{'sweep.md' if sweep else 'report.md'}")
    return 0
