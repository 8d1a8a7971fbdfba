"""``riskmpc train-rl``: train the RL baseline (extra ``rl``).

The RL package is imported only when the command runs, so ``riskmpc --help`` and the
other commands never load it.
"""

from __future__ import annotations

import argparse
import sys

DEFAULT_OUT = "runs/rl"
#: options that map one-to-one onto :class:`riskmpc.agents.rl.training.TrainSettings` fields
SETTINGS_OPTIONS = ("algo", "timesteps", "seed", "n_envs", "eval_every", "learning_starts")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``train-rl`` parser (without importing the RL package)."""
    p = subparsers.add_parser(
        "train-rl", help="train a stable-baselines3 agent on the hidden-parameter cart-pole",
        description="Train an SB3 agent on riskmpc/HiddenCartPole-v0 with theta re-drawn from "
                    "the prior every episode. Writes OUT/model.zip (latest checkpoint), "
                    "OUT/best_model.zip, OUT/curve.csv, OUT/curve.png and OUT/settings.json. "
                    "Load the result with make_agent('sac', model, path='OUT/best_model.zip').",
        epilog="An option left out takes its default from riskmpc.agents.rl.TrainSettings; "
               "OUT/settings.json records every value used.")
    p.add_argument("--algo",
                   help="SB3 algorithm with continuous actions: sac, td3, ddpg, ppo, a2c "
                        "(the 'sac' agent loads SAC models)")
    p.add_argument("--timesteps", type=int, help="environment steps to train for")
    p.add_argument("--seed", type=int, help="seeds SB3 and the training envs")
    p.add_argument("--out", default=DEFAULT_OUT, help="output directory (default: %(default)s)")
    p.add_argument("--n-envs", type=int, help="parallel training environments")
    p.add_argument("--eval-every", type=int,
                   help="evaluate on the fixed seeded episodes and checkpoint every this many "
                        "steps")
    p.add_argument("--learning-starts", type=int,
                   help="random-action steps before off-policy updates")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Train with the given options, scoring checkpoints with the harness's metrics."""
    from riskmpc.agents.rl.training import TrainSettings, train
    from riskmpc.evaluation.policy_episodes import evaluate_episodes

    given = {name: getattr(args, name) for name in SETTINGS_OPTIONS
             if getattr(args, name) is not None}
    try:
        path = train(TrainSettings(**given), args.out, evaluate=evaluate_episodes,
                     progress=not args.no_progress)
    except (ImportError, ValueError) as exc:
        print(f"riskmpc train-rl: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} and best_model.zip, curve.csv, curve.png, settings.json in {args.out}")
    return 0
