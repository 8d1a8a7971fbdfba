"""``riskmpc train-rl``: train the RL baseline (extra ``rl``).

The RL package is imported only when the command runs, so ``riskmpc --help`` and the
other commands never load it. Besides the training run (see
:mod:`riskmpc.agents.rl.training`) it writes ``OUT/evaluate.toml``, a preset that runs
the trained policy as agent ``ALGO-trained``: ``riskmpc evaluate OUT/evaluate.toml``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from riskmpc.evaluation.run.logs import LOGGER

DEFAULT_OUT = "runs/rl"
#: options that map one-to-one onto :class:`riskmpc.agents.rl.training.TrainSettings` fields
SETTINGS_OPTIONS = ("algo", "timesteps", "seed", "n_envs", "eval_every", "learning_starts")
#: rl-zoo's keys that the options above override (rl-zoo: the command line wins)
ZOO_KEYS = {"timesteps": "n_timesteps", "n_envs": "n_envs"}
EXIT_CODES = ("exit codes: 0 trained; 2 invalid input (an option, the hyperparameter file) or "
              "a missing package (the rl extra, tensorboard)")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``train-rl`` parser (without importing the RL package)."""
    p = subparsers.add_parser(
        "train-rl", help="train a stable-baselines3 agent on the hidden-parameter cart-pole",
        description="Train an SB3 agent on riskmpc/HiddenCartPole-v0 with theta re-drawn from "
                    "the prior every episode. Writes OUT/model.zip (latest checkpoint), "
                    "OUT/best_model.zip, OUT/curve.csv, OUT/curve.png, OUT/settings.json, SB3's "
                    "OUT/progress.csv, a Monitor CSV per env (OUT/0.monitor.csv, ...) and "
                    "OUT/evaluate.toml: `riskmpc evaluate OUT/evaluate.toml` evaluates the "
                    "policy (docs/rl.md).",
        epilog="An option left out takes its value from --hyperparams, else from "
               "riskmpc.agents.rl.TrainSettings; OUT/settings.json records every value used. "
               + EXIT_CODES)
    p.add_argument("--algo", choices=("sac", "td3", "ppo"),
                   help="SB3 algorithm (default: sac)")
    p.add_argument("--hyperparams", type=Path, metavar="FILE",
                   help="rl-baselines3-zoo hyperparameter YAML: the env id "
                        "riskmpc/HiddenCartPole-v0, then rl-zoo's keys (n_timesteps, n_envs, "
                        "policy, policy_kwargs, learning_rate, ...)")
    p.add_argument("--timesteps", type=int, help="environment steps to train for")
    p.add_argument("--seed", type=int, help="seeds SB3 and the training envs")
    p.add_argument("--out", default=DEFAULT_OUT, type=Path,
                   help="output directory (default: %(default)s)")
    p.add_argument("--n-envs", type=int, help="parallel training environments")
    p.add_argument("--eval-every", type=int,
                   help="evaluate on the fixed seeded episodes and checkpoint every this many "
                        "steps")
    p.add_argument("--learning-starts", type=int,
                   help="random-action steps before off-policy updates")
    p.add_argument("--tensorboard", type=Path, metavar="DIR",
                   help="also log to TensorBoard, in DIR/ALGO_N (needs the tensorboard package)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (shown only when stderr is a terminal; a log gets one "
                        "line per evaluation)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Train with the given options, scoring checkpoints with the harness's metrics."""
    import riskmpc.envs
    from riskmpc.agents.rl.hyperparams import read_hyperparams
    from riskmpc.agents.rl.training import TrainSettings, train
    from riskmpc.evaluation.run.policy_episodes import evaluate_episodes

    given = {name: getattr(args, name) for name in SETTINGS_OPTIONS
             if getattr(args, name) is not None}
    try:
        hyperparams = ({} if args.hyperparams is None
                       else read_hyperparams(args.hyperparams, riskmpc.envs.ENV_ID))
        for option, key in ZOO_KEYS.items():
            if key in hyperparams and option not in given:
                given[option] = int(float(hyperparams[key]))  # YAML writes 2e4 as a string
        settings = TrainSettings(**given, hyperparams=hyperparams)
        path = train(settings, args.out, evaluate=evaluate_episodes, tensorboard=args.tensorboard,
                     progress=not args.no_progress, log=lambda m: LOGGER.info("train-rl: %s", m))
        preset = write_evaluate_preset(Path(args.out), settings.algo)
    except (ImportError, ValueError, OSError) as exc:
        print(f"riskmpc train-rl: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} and best_model.zip, curve.csv, curve.png, settings.json, progress.csv, "
          f"the Monitor CSVs and evaluate.toml in {args.out}\n"
          f"evaluate it: riskmpc evaluate {preset} (add --agents {settings.algo}-trained,"
          "risk-averse,... to compare)")
    return 0


def write_evaluate_preset(out: Path, algo: str) -> Path:
    """``out/evaluate.toml``: a preset whose one agent, ``ALGO-trained``, is the policy in
    ``out/best_model.zip`` (a variant of :data:`riskmpc.agents.rl.agent.AGENT_CLASSES`'
    class for ``algo``); other keys take the presets' defaults."""
    from riskmpc.agents.rl.agent import AGENT_CLASSES

    cls = AGENT_CLASSES[algo]
    name = f"{algo}-trained"
    policy = (out / "best_model.zip").resolve()
    text = (f"# written by `riskmpc train-rl --algo {algo}`: `riskmpc evaluate {out}/evaluate.toml`\n"
            f"agents = [\"{name}\"]\n\n[agent.{name}]\n"
            f"agent = \"riskmpc.agents.rl:{cls.__name__}\"\npath = {_toml_string(str(policy))}\n")
    path = out / "evaluate.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _toml_string(text: str) -> str:
    """``text`` as a TOML basic string."""
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'
