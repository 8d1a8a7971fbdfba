"""Command-line options shared by ``riskmpc evaluate`` and ``riskmpc sweep``."""

from __future__ import annotations

import argparse
from pathlib import Path

from riskmpc.evaluation.backends import BACKENDS
from riskmpc.evaluation.presets import preset_names


def agent_list(text: str) -> list[str]:
    """``"a,b c"`` -> ``["a", "b", "c"]``."""
    return [a for a in text.replace(",", " ").split() if a]


def add_preset_options(parser: argparse.ArgumentParser, episodes_help: str) -> None:
    """PRESET, ``--agents``, ``--set KEY=VALUE`` (repeatable), ``--episodes``, ``--seed``."""
    parser.add_argument("preset", nargs="?", default="default", metavar="PRESET|FILE",
                        help=f"a shipped preset {preset_names()} or a TOML file (default: "
                             "default)")
    parser.add_argument("--agents", type=agent_list, default=None, metavar="A,B,...",
                        help="agents to run instead of the preset's ('all' = every installed "
                             "agent): installed names, the preset's variants, or module:Class")
    parser.add_argument("--set", action="append", default=[], dest="overrides",
                        metavar="KEY=VALUE",
                        help="change a preset key (TOML value, checked like the file's), e.g. "
                             "env.noise_std=0.02, agent.risk-averse.level=0.95, "
                             "env.params.m=0.3; repeatable")
    parser.add_argument("--episodes", type=int, default=None, help=episodes_help)
    parser.add_argument("--seed", type=int, default=None, help="root seed (>= 0)")


def add_backend_options(parser: argparse.ArgumentParser) -> None:
    """``--backend``, ``--workers``, ``--scheduler``."""
    parser.add_argument("--backend", choices=BACKENDS, default="process",
                        help="where episodes run (default: process, a local pool)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes for process/dask (default: number of cores)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="address of a running Dask scheduler (with --backend dask); "
                             "without it a local Dask cluster is started")


def add_output_flags(parser: argparse.ArgumentParser) -> None:
    """``--no-progress``, ``--no-figures``, ``--debug``."""
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an invalid input or OS error (normally one "
                             "line)")


def add_folder_options(parser: argparse.ArgumentParser, folder: str, default: str,
                       missing: str) -> None:
    """``--out DIR`` (``folder`` holds the results, ``default`` when not given) and
    ``--resume`` (runs exactly the ``missing`` ones)."""
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help=f"{folder} (default: {default})")
    parser.add_argument("--resume", action="store_true",
                        help=f"complete the {folder.split()[0]} in --out (same command): run "
                             f"exactly the missing {missing}")
