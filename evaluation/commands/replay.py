"""``riskmpc replay RUN --agent NAME --episode I --out FILE.gif|.mp4``: watch a stored episode."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from riskmpc.evaluation.run.logs import LOGGER

if TYPE_CHECKING:
    from riskmpc.evaluation.results.store import ResultsStore

EXIT_BAD_INPUT = 2


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replay", help="render a stored episode as a GIF or MP4 (cart, estimate, credible box)",
        description="Draw one stored episode of a `riskmpc evaluate` run: the cart-pole (the "
                    "view follows the cart) and beside it theta's prior box with theta*, the "
                    "agent's estimate, its credible box and its ambiguity set at every step. "
                    "Needs the 'render' extra (pygame; moviepy for .mp4) and Pillow.")
    p.add_argument("run_dir", type=Path, metavar="RUN", help="the results folder of a run")
    p.add_argument("--agent", required=True, help="the agent whose episode to draw")
    p.add_argument("--episode", type=int, default=0, help="episode index (default 0)")
    p.add_argument("--out", type=Path, required=True, metavar="FILE",
                   help="where to write: FILE.gif or FILE.mp4")
    p.add_argument("--fps", type=float, default=None,
                   help="frames per second (default: real time, 1 / dt)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from gymnasium.error import DependencyNotInstalled

    from riskmpc.evaluation.results.store import ResultsStore, StoreError

    try:
        return _replay(args, ResultsStore)
    except (StoreError, ValueError, ImportError, DependencyNotInstalled, OSError) as exc:
        print(f"riskmpc replay: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _replay(args: argparse.Namespace, store_cls: type[ResultsStore]) -> int:
    from riskmpc.envs.model import CartPoleModel
    from riskmpc.evaluation.report import replay

    if args.out.suffix.lower() not in replay.FORMATS:
        raise ValueError(f"--out must end in {' or '.join(replay.FORMATS)}, got {args.out.name!r}")
    if args.fps is not None and not args.fps > 0:
        raise ValueError(f"--fps must be > 0, got {args.fps}")
    store = store_cls.open(args.run_dir)
    records = {(r["agent"], r["episode"]): r for r in store.records()}
    record = records.get((args.agent, args.episode))
    if record is None:
        have = sorted({a for a, _ in records})
        raise ValueError(f"{args.run_dir} has no episode {args.episode} of agent "
                         f"{args.agent!r} (agents: {have})")
    if record["status"] != "ok" or not record.get("trajectory"):
        raise ValueError(f"episode {args.episode} of {args.agent!r} failed ({record['error']}): "
                         "there is no trajectory to draw")
    env = store.config.get("env", {})
    bounds: dict[str, Any] = {k: tuple(env[k]) for k in ("mass_bounds", "length_bounds") if k in env}
    model = CartPoleModel(**bounds)
    fps = args.fps or 1.0 / model.dt
    title = f"{args.agent}, episode {args.episode}"
    n = replay.write(replay.frames(store.trajectory(record), model, title), args.out, fps)
    LOGGER.info("wrote %s (%d frames at %g fps)", args.out, n, fps)
    print(args.out)
    return 0
