"""Command-line options shared by ``riskmpc evaluate`` and ``riskmpc sweep``."""

from __future__ import annotations

import argparse
from pathlib import Path

from riskmpc.evaluation.config.presets import preset_names
from riskmpc.evaluation.run.backends import BACKENDS
from riskmpc.evaluation.run.time_limit import DEFAULT_TIMEOUT


def agent_list(text: str) -> list[str]:
    """``"a,b c"`` -> ``["a", "b", "c"]``."""
    return [a for a in text.replace(",", " ").split() if a]


def add_preset_options(parser: argparse.ArgumentParser, episodes_help: str,
                       resumable: bool = False) -> None:
    """PRESET, ``--agents``, ``--set KEY=VALUE`` (repeatable), ``--episodes``, ``--seed``.
    ``resumable``: PRESET defaults to None (``default``, or the run's own config with
    ``--resume``)."""
    parser.add_argument("preset", nargs="?", default=None if resumable else "default",
                        metavar="PRESET|FILE",
                        help=f"a shipped preset {preset_names()} or a TOML file (default: "
                             "default" + ("; with --resume: the run's own config)" if resumable
                                          else ")"))
    parser.add_argument("--agents", type=agent_list, default=None, metavar="A,B,...",
                        help="agents to run instead of the preset's ('all' = every installed "
                             "agent): installed names, the preset's variants, or module:Class")
    parser.add_argument("--set", action="append", default=[], dest="overrides",
                        metavar="KEY=VALUE",
                        help="change a preset key (TOML value, checked like the file's), e.g. "
                             "env.noise_std=0.02, agent.risk-averse.coverage=0.95, "
                             "env.params.m=0.3; repeatable")
    parser.add_argument("--episodes", type=int, default=None, help=episodes_help)
    parser.add_argument("--seed", type=int, default=None, help="root seed (>= 0)")


def add_backend_options(parser: argparse.ArgumentParser) -> None:
    """``--backend``, ``--workers``, ``--scheduler``, ``--connect-timeout``,
    ``--episode-timeout``."""
    parser.add_argument("--backend", choices=BACKENDS, default="process",
                        help="where episodes run (default: process, a local pool)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes for process/dask, and for the report after the run "
                             "(default: number of cores)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="address of a running Dask scheduler (with --backend dask); "
                             "without it a local Dask cluster is started")
    parser.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                        help="seconds to wait for the Dask scheduler of --scheduler (default: "
                             "10); it is reached before the results folder is made")
    parser.add_argument("--episode-timeout", type=float, default=DEFAULT_TIMEOUT, metavar="S",
                        help=f"wall-time limit of one episode in seconds (default: "
                             f"{DEFAULT_TIMEOUT:g}); an episode over it is recorded as failed "
                             "('timed out after S s') and the run goes on")


def add_output_flags(parser: argparse.ArgumentParser) -> None:
    """``--no-progress``, ``--no-figures``, ``--debug``."""
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress (a bar on a terminal, a line per tenth of the run in "
                             "a log)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an invalid input or OS error (normally one "
                             "line)")


def add_folder_options(parser: argparse.ArgumentParser, folder: str, default: str,
                       missing: str, own_config: bool = False) -> None:
    """``--out DIR`` (``folder`` holds the results, ``default`` when not given) and
    ``--resume`` (runs exactly the ``missing`` ones); ``own_config``: resume reads the
    folder's config.json; and ``--force`` (resume across a code change)."""
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help=f"{folder} (default: {default})")
    if own_config:
        parser.add_argument("--resume", action="store_true",
                            help=f"complete the {folder.split()[0]} in --out from its own "
                                 f"config.json: run exactly the missing {missing}; options "
                                 "that contradict the run are errors, but a larger "
                                 "--episodes extends it")
    else:
        parser.add_argument("--resume", action="store_true",
                            help=f"complete the {folder.split()[0]} in --out (same command): "
                                 f"run exactly the missing {missing}")
    parser.add_argument("--force", action="store_true",
                        help="with --resume: resume even if riskmpc's version or git commit, or "
                             "an agent's code, differs from what the folder recorded")
