"""The ``riskmpc`` command line.

Each subcommand lives in its own module with ``register(subparsers)``, which adds its
parser and sets ``func``; the list below is the only place that knows them all.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from riskmpc.evaluation.run import logs
from riskmpc.evaluation.run.interrupts import exit_code, handling_signals, signal_name

SUBCOMMAND_MODULES: tuple[str, ...] = ("riskmpc.evaluation.commands.agents",
                                     "riskmpc.evaluation.commands.evaluate",
                                     "riskmpc.evaluation.commands.sweep",
                                     "riskmpc.evaluation.commands.report",
                                     "riskmpc.evaluation.commands.train_rl",
                                     "riskmpc.evaluation.commands.bench",
                                     "riskmpc.evaluation.commands.replay")


def build_parser() -> argparse.ArgumentParser:
    """The full ``riskmpc`` parser with every subcommand."""
    from riskmpc import __version__  # here, not at import: main() guards Ctrl-C sooner

    parser = argparse.ArgumentParser(
        prog="riskmpc",
        description="Learning-based, risk-averse MPC on a cart-pole with hidden mass and length.")
    parser.add_argument("--version", action="version",
                        version=f"riskmpc {__version__}")
    _add_verbosity(parser, argparse.SUPPRESS)
    subparsers = parser.add_subparsers(title="commands", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    for sub in subparsers.choices.values():  # also after the command: riskmpc evaluate -q
        _add_verbosity(sub, argparse.SUPPRESS)
    return parser


def _add_verbosity(parser: argparse.ArgumentParser, default: object) -> None:
    group = parser.add_mutually_exclusive_group()
    group.add_argument("-v", "--verbose", action="count", default=default,
                       help="more detail on stderr (-v: debug messages)")
    group.add_argument("-q", "--quiet", action="store_true", default=default,
                       help="only warnings and errors on stderr (no progress)")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``riskmpc`` console script; returns the exit code.

    SIGINT and SIGTERM stop any command with one line and exit code 130 or 143 (see
    :mod:`riskmpc.evaluation.run.interrupts`), whenever they arrive, start-up included.
    """
    with handling_signals():
        try:
            parser = build_parser()
            args = parser.parse_args(argv)
            args.argv = list(sys.argv[1:] if argv is None else argv)  # recorded by sweeps
            logs.configure(-1 if getattr(args, "quiet", False) else getattr(args, "verbose", 0))
            if not hasattr(args, "func"):
                parser.print_help()
                return 2
            return int(args.func(args) or 0)
        except KeyboardInterrupt as exc:
            print(f"riskmpc: interrupted ({signal_name(exc)})", file=sys.stderr)
            return exit_code(exc)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
