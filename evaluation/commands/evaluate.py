"""``riskmpc evaluate``: the paired Monte Carlo comparison, with its report."""

from __future__ import annotations

import argparse
import secrets
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from riskmpc.agents.registry import MissingExtraError
from riskmpc.evaluation.commands.options import (
    add_backend_options,
    add_folder_options,
    add_output_flags,
    add_preset_options,
)
from riskmpc.evaluation.config.presets import PresetError, RunConfig, load_run_config
from riskmpc.evaluation.results.store import StoreError
from riskmpc.evaluation.run.interrupts import exit_code, interrupt_behind, signal_name
from riskmpc.evaluation.run.logs import LOGGER

EXIT_FAILED_EPISODES = 1
EXIT_BAD_INPUT = 2
EXIT_ABORTED = 3
EXIT_CODES = ("exit codes: 0 every episode ran; 1 some episode failed (see report.md); "
              "2 invalid input, an unusable results folder or a missing extra (nothing ran); "
              "3 stopped by an OS error (a full disk, a folder made read-only): the finished "
              "episodes are "
              "kept and --resume completes the run; 130 Ctrl-C (SIGINT), 143 SIGTERM: the "
              "workers are stopped, the finished episodes kept, --resume completes the run")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate", help="run the paired Monte Carlo comparison and write its report",
        allow_abbrev=False,
        description="Run every agent of a preset on the same episodes (same true theta, same "
                    "noise), write one JSON line and one trajectory file per episode as it "
                    "finishes, then the report (summary table, paired tests, figures).",
        epilog=EXIT_CODES)
    add_preset_options(p, "episodes per agent", resumable=True)
    add_backend_options(p)
    add_folder_options(p, "run folder", "runs/<preset>-<UTC timestamp>-<random>",
                       "(agent, episode) pairs", own_config=True)
    add_output_flags(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    return guarded("evaluate", _evaluate, args)


def guarded(command: str, body: Callable[[argparse.Namespace], int],
            args: argparse.Namespace) -> int:
    """``body(args)``; an invalid input, a missing extra or an OS error before the run is
    one line on stderr and exit code 2 (its traceback with ``--debug``)."""
    try:
        return body(args)
    except (PresetError, StoreError, ValueError, OSError, MissingExtraError) as exc:
        if args.debug:
            raise
        print(f"riskmpc {command}: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _evaluate(args: argparse.Namespace) -> int:
    from riskmpc.evaluation.report.report import write_report
    from riskmpc.evaluation.run.backends import call_runner
    from riskmpc.evaluation.run.runner import evaluate

    if args.resume:
        config, warnings = _resumed_config(args)
    else:
        config, warnings = load_run_config(args.preset or "default", agents=args.agents,
                                           episodes=args.episodes, seed=args.seed,
                                           overrides=args.overrides)
    for warning in warnings:
        LOGGER.warning("warning: %s", warning)
    out = args.out or default_out(config.name)
    result, code = run_and_report(
        "evaluate", "run", args, out, "config.json",
        lambda: evaluate(config, out, backend=args.backend, workers=args.workers,
                         scheduler=args.scheduler, resume=args.resume,
                         progress=not args.no_progress, connect_timeout=args.connect_timeout,
                         force=args.force, episode_timeout=args.episode_timeout,
                         command=shlex.join(["riskmpc", *getattr(args, "argv", [])])),
        lambda: write_report(out, figures=not args.no_figures,
                             run_calls=call_runner(args.backend, args.workers)))
    if code is not None:
        return code
    return finish("evaluate", result, f"results and report in {out}/ (report.md)",
                  f"{out}/report.md and {out}/results.jsonl")


def finish(command: str, result: Any, written: str, failures: str) -> int:
    """Print what ran and where it went (``written``); the exit code: 1 when an episode
    failed (named on stderr with where to look, ``failures``), else 0."""
    print(f"\n{result.ran} episode(s) run, {result.skipped} already done; {written}")
    if result.failed_total:
        print(f"riskmpc {command}: {result.failed_total} episode(s) failed; see {failures}",
              file=sys.stderr)
        return EXIT_FAILED_EPISODES
    return 0


def run_and_report(command: str, noun: str, args: argparse.Namespace, out: Path, marker: str,
                   run: Callable[[], Any], report: Callable[[], str]) -> tuple[Any, int | None]:
    """``(run(), None)`` after printing ``report()``, or ``(None, exit code)`` with one line
    on stderr: the run stopped by an OS error (3), by Ctrl-C or SIGTERM (130, 143; the
    finished episodes are kept if ``out/marker`` exists), or its report not written (3)."""
    from riskmpc.evaluation.run.runner import RunAborted, os_error_message

    try:
        result = run()
    except RunAborted as exc:
        if args.debug:
            raise
        print(f"riskmpc {command}: error: {exc}", file=sys.stderr)
        return None, EXIT_ABORTED
    except BaseException as exc:  # Ctrl-C or SIGTERM, also one that broke a clean-up
        interrupt = interrupt_behind(exc)
        if interrupt is None:
            raise
        kept = (f"the finished episodes are kept in {out}/: the same command with `--out {out} "
                f"--resume` completes the {noun}") if (out / marker).exists() else "nothing ran"
        print(f"riskmpc {command}: interrupted ({signal_name(interrupt)}); {kept}",
              file=sys.stderr)
        return None, exit_code(interrupt)
    try:
        print(report())
    except OSError as exc:
        if args.debug:
            raise
        print(f"riskmpc {command}: error: the report could not be written, "
              f"{os_error_message(exc, out)}; the results are complete: `riskmpc report {out}` "
              "writes it", file=sys.stderr)
        return None, EXIT_ABORTED
    return result, None


def default_out(name: str) -> Path:
    """``runs/<name>-<UTC time>-<random>``: two runs started in the same second get two
    folders."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    return Path("runs") / f"{name}-{stamp}-{secrets.token_hex(3)}"


_OPTIONS = {"agents": "--agents", "seed": "--seed"}
_MISSING = object()


def _differences(mine: Any, theirs: Any, where: str = "") -> list[tuple[str, Any]]:
    """``(dotted key, the run's value)`` of every leaf where config ``mine`` differs from
    the run's ``theirs`` (the value :data:`_MISSING` if the run has no such key)."""
    if not (isinstance(mine, dict) and isinstance(theirs, dict)):
        return [] if mine == theirs else [(where, theirs)]
    out = []
    for key in sorted(set(mine) | set(theirs)):
        path = f"{where}.{key}" if where else str(key)
        out += (_differences(mine[key], theirs[key], path) if key in mine and key in theirs
                else [(path, theirs.get(key, _MISSING))])
    return out


def _blamed(args: argparse.Namespace, differ: list[tuple[str, Any]]) -> str:
    """The option that was given and makes the first difference: ``--agents``, ``--seed``,
    ``--set KEY`` or (else) the PRESET."""
    keys = [k for k, _ in differ]
    for key, option in _OPTIONS.items():
        if getattr(args, key, None) is not None and key in keys:
            return option
    for override in args.overrides or []:
        name = override.partition("=")[0].strip()
        path = "agent_configs." + name[len("agent."):] if name.startswith("agent.") else name
        if any(k == path or k.startswith(path + ".") for k in keys):
            return f"--set {name}"
    return f"PRESET {args.preset}"


def _shown(differ: list[tuple[str, Any]], most: int = 3) -> str:
    """The first ``most`` differing keys with the run's value (when it is short): one line
    however large the configs."""
    def one(key: str, value: Any) -> str:
        if value is _MISSING:
            return f"{key} (not in the run)"
        text = repr(value)
        return f"{key} (the run's: {text})" if len(text) <= 40 else key
    more = f" and {len(differ) - most} more" if len(differ) > most else ""
    return "it differs in " + ", ".join(one(k, v) for k, v in differ[:most]) + more


def _resumed_config(args: argparse.Namespace) -> tuple[RunConfig, list[str]]:
    """The config of the run in ``--out`` and the options' changes to it: none but a
    larger ``--episodes`` (an extended run); a contradiction is a :class:`PresetError`
    naming the option."""
    from riskmpc.evaluation.results.folder_kind import refuse_other_kind
    from riskmpc.evaluation.run.runner import stored_config

    if args.out is None:
        raise PresetError("--resume needs --out DIR (the run to complete)")
    refuse_other_kind(args.out, "run")
    if args.overrides and args.preset is None:
        raise PresetError("--set with --resume needs the PRESET too (or leave --set out to "
                          "resume with the run's own config)")
    stored = stored_config(args.out)
    episodes = stored.episodes if args.episodes is None else args.episodes
    if args.preset is not None:
        given, warnings = load_run_config(args.preset, agents=args.agents, episodes=episodes,
                                          seed=args.seed, overrides=args.overrides)
    else:
        agents = (stored.agents if args.agents is None else
                  load_run_config("default", agents=args.agents)[0].agents)
        given, warnings = replace(stored, agents=agents, episodes=episodes,
                                  seed=stored.seed if args.seed is None else args.seed), []
    if episodes < stored.episodes:
        raise PresetError(f"--episodes {episodes} is fewer than the {stored.episodes} episodes "
                          f"of the run in {args.out}: a run can be extended, not shortened")
    mine, theirs = replace(given, episodes=stored.episodes).to_json(), stored.to_json()
    differ = sorted(_differences(mine, theirs), key=lambda d: (d[0].count("."), d[0]))
    if differ:
        raise PresetError(f"{_blamed(args, differ)} contradicts the run in {args.out}: "
                          f"{_shown(differ)}; leave it out to resume with the run's own "
                          "config, or choose another --out")
    return given, warnings


def _one_line(exc: Exception) -> str:
    from riskmpc.evaluation.config.bounded_text import shorten
    from riskmpc.evaluation.run.runner import os_error_message

    if isinstance(exc, OSError):
        return shorten(os_error_message(exc, None), 1000)
    return shorten(str(exc), 1000)  # each quoted value is cut to ~200 characters already
