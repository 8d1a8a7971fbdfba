"""``riskmpc report DIR``: rebuild the table and figures from saved results."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from riskmpc.evaluation.store import StoreError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report", help="rebuild the summary table, paired tests and figures of a results folder",
        description="Read DIR/results.jsonl and the trajectory files of a `riskmpc evaluate` "
                    "run (finished or not) and write summary.md, summary.csv, the PNG figures "
                    "and report.md into DIR; print the summary table. For a `riskmpc sweep` "
                    "folder: write sweep.csv, sweep.md and heatmaps/ from its cells.")
    p.add_argument("dir", type=Path, metavar="DIR", help="the results folder of a run")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from riskmpc.evaluation.report import write_report
    from riskmpc.evaluation.sweep_report import is_sweep, write_sweep_report

    sweep = is_sweep(args.dir)
    try:
        if sweep:
            table = write_sweep_report(args.dir, figures=not args.no_figures)
        else:
            table = write_report(args.dir, figures=not args.no_figures)
    except StoreError as exc:
        print(f"riskmpc report: error: {exc}", file=sys.stderr)
        return 2
    print(table)
    print(f"\nreport written to {args.dir}/{'sweep.md' if sweep else 'report.md'}")
    return 0
