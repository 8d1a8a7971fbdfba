"""``riskmpc train-rl``: train the RL baseline (extra ``rl``)."""

from __future__ import annotations

import argparse
import sys

DEFAULT_OUT = "runs/rl"


def register(subparsers: argparse._SubParsersAction) -> None:
    from riskmpc.agents.rl.training import TrainSettings

    d = TrainSettings()
    p = subparsers.add_parser(
        "train-rl", help="train a stable-baselines3 agent on the hidden-parameter cart-pole",
        description="Train an SB3 agent on riskmpc/HiddenCartPole-v0 with theta re-drawn from "
                    "the prior every episode. Writes OUT/model.zip (latest checkpoint), "
                    "OUT/best_model.zip, OUT/curve.csv, OUT/curve.png and OUT/settings.json. "
                    "Load the result with make_agent('sac', model, path='OUT/best_model.zip').")
    p.add_argument("--algo", default=d.algo,
                   help="SB3 algorithm with continuous actions: sac, td3, ddpg, ppo, a2c "
                        "(default: %(default)s; the 'sac' agent loads SAC models)")
    p.add_argument("--timesteps", type=int, default=d.timesteps, help="default: %(default)s")
    p.add_argument("--seed", type=int, default=d.seed, help="default: %(default)s")
    p.add_argument("--out", default=DEFAULT_OUT, help="output directory (default: %(default)s)")
    p.add_argument("--n-envs", type=int, default=d.n_envs, help="default: %(default)s")
    p.add_argument("--eval-every", type=int, default=d.eval_every,
                   help="evaluate on the fixed seeded episodes and checkpoint every this many "
                        "steps (default: %(default)s)")
    p.add_argument("--learning-starts", type=int, default=d.learning_starts,
                   help="random-action steps before off-policy updates (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from riskmpc.agents.rl.training import TrainSettings, train

    try:
        settings = TrainSettings(algo=args.algo, timesteps=args.timesteps, seed=args.seed,
                                 n_envs=args.n_envs, eval_every=args.eval_every,
                                 learning_starts=args.learning_starts)
        path = train(settings, args.out, progress=not args.no_progress)
    except (ImportError, ValueError) as exc:
        print(f"riskmpc train-rl: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} and best_model.zip, curve.csv, curve.png, settings.json in {args.out}")
    return 0
