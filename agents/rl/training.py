"""Training an SB3 agent on ``riskmpc/HiddenCartPole-v0`` with theta re-drawn every episode.

Used by ``riskmpc train-rl``. Writes into ``out``: ``model.zip`` (latest checkpoint, saved
at every evaluation), ``best_model.zip`` (best evaluation so far), ``curve.csv``,
``curve.png``, ``settings.json`` (every setting and library version), SB3's logs
(``progress.csv`` through SB3's logger, with TensorBoard events in ``tensorboard/ALGO_N``
when asked) and one Monitor CSV per training env (``0.monitor.csv``, ...: the env's own
reward per episode, as rl-zoo writes them).

This module does not know the evaluation harness: the caller passes the function that
scores the policy (an :data:`EvaluateFn`, e.g.
:func:`riskmpc.evaluation.run.policy_episodes.evaluate_episodes`).
"""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import json
import math
import os
import platform
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

import riskmpc.envs
from riskmpc.agents.rl.features import PolicyFeatures, RewardScale, TrainingCost, policy_features
from riskmpc.agents.rl.hyperparams import algorithm_kwargs
from riskmpc.agents.rl.sb3_import import import_sb3

OFF_POLICY = ("sac", "td3")
#: the algorithms ``train-rl`` trains and the harness loads (riskmpc.agents.rl.agent)
ALGOS = ("sac", "td3", "ppo")
CURVE_FIELDS = ("timesteps", "wall_s", "mean_cost", "std_cost", "success_rate",
                "mean_tracking_error", "mean_violations")

#: ``evaluate(act, seeds)``: one episode per env reset seed with ``act(state) -> force``;
#: returns per-episode arrays keyed ``total_cost``, ``tracking_error``, ``violations`` and
#: ``success`` (the curve's columns are their means).
EvaluateFn = Callable[[Callable[[NDArray[np.float64]], Any], Sequence[int]],
                      Mapping[str, NDArray[np.float64]]]


@dataclass(frozen=True)
class TrainSettings:
    """Everything a training run depends on (written to ``settings.json``).

    Attributes:
        algo: SB3 algorithm, one of :data:`ALGOS`.
        timesteps: environment steps to train for.
        seed: seeds SB3, the training envs (env i gets ``seed + i``) and nothing else.
        n_envs: parallel training environments (DummyVecEnv, one process).
        reward_scale: training reward = reward_scale * env reward (evaluation is unscaled).
        back_swing, violation_cost: the training reward's angle term (see
            :class:`TrainingCost`).
        gamma, learning_rate, batch_size, buffer_size, learning_starts: SB3 hyperparameters
            (the last three for off-policy algorithms only).
        net_arch: hidden layer widths of the actor and the critic(s).
        eval_every: evaluate (and checkpoint) every this many steps.
        eval_seeds: reset seeds of the fixed evaluation episodes (theta from the prior).
        hyperparams: rl-zoo hyperparameters for the algorithm (:mod:`~riskmpc.agents.rl.
            hyperparams`, raw values); they override the fields above where they overlap
            (``gamma``, ``learning_rate``, ``batch_size``, ...; ``policy_kwargs.net_arch``
            over ``net_arch``).
    """

    algo: str = "sac"
    timesteps: int = 200_000
    seed: int = 0
    n_envs: int = 1
    reward_scale: float = 0.01
    back_swing: float = 0.5
    violation_cost: float = 10.0
    gamma: float = 0.99
    learning_rate: float = 1e-3
    batch_size: int = 256
    buffer_size: int = 200_000
    learning_starts: int = 2_000
    net_arch: tuple[int, ...] = (128, 128)
    eval_every: int = 5_000
    eval_seeds: tuple[int, ...] = tuple(range(10_000, 10_010))
    hyperparams: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "algo", self.algo.lower())
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algorithm {self.algo!r} for train-rl; choose one of "
                             f"{', '.join(ALGOS)} (continuous actions, loaded by the harness)")
        object.__setattr__(self, "net_arch", tuple(int(w) for w in self.net_arch))
        object.__setattr__(self, "eval_seeds", tuple(int(s) for s in self.eval_seeds))
        for name in ("timesteps", "n_envs", "batch_size", "buffer_size", "eval_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.learning_starts < 0:
            raise ValueError(f"learning_starts must be >= 0, got {self.learning_starts}")
        for name in ("learning_rate", "reward_scale"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a finite positive number, got {value!r}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not self.eval_seeds:
            raise ValueError("eval_seeds must name at least one evaluation episode")


def make_training_env(reward_scale: float, back_swing: float, violation_cost: float,
                       monitor_file: str | None = None) -> gym.Env:
    """``riskmpc/HiddenCartPole-v0`` with :class:`TrainingCost`, :class:`PolicyFeatures`
    and :class:`RewardScale` (the training reward; evaluation uses the bare env); with
    ``monitor_file``, SB3's ``Monitor`` on the bare env writes its episodes there."""
    env: gym.Env = gym.make(riskmpc.envs.ENV_ID)
    if monitor_file is not None:
        from stable_baselines3.common.monitor import Monitor

        env = Monitor(env, monitor_file)
    return RewardScale(PolicyFeatures(TrainingCost(env, back_swing, violation_cost)), reward_scale)


def algorithm_kwargs_of(s: TrainSettings) -> dict[str, Any]:
    """The SB3 constructor keywords of ``s``: its fields, then its ``hyperparams`` over them."""
    kwargs: dict[str, Any] = {"gamma": s.gamma, "learning_rate": s.learning_rate}
    if s.algo in OFF_POLICY:
        kwargs.update(batch_size=s.batch_size, buffer_size=s.buffer_size,
                      learning_starts=s.learning_starts)
    kwargs.update(algorithm_kwargs(s.hyperparams, n_actions=1, source="--hyperparams"))
    policy_kwargs = dict(kwargs.get("policy_kwargs") or {})
    policy_kwargs.setdefault("net_arch", list(s.net_arch))
    kwargs["policy_kwargs"] = policy_kwargs
    return kwargs


def make_model(settings: TrainSettings, venv: Any) -> Any:
    """The SB3 model of ``settings`` on ``venv``; an unknown hyperparameter is a
    ``ValueError`` naming it."""
    cls = getattr(import_sb3(), settings.algo.upper())
    kwargs = algorithm_kwargs_of(settings)
    try:
        return cls("MlpPolicy", venv, seed=settings.seed, device="cpu", verbose=0, **kwargs)
    except TypeError as exc:
        raise ValueError(f"{settings.algo.upper()} does not take these hyperparameters: "
                         f"{exc}") from None


def make_logger(out: Path, algo: str, tensorboard: str | os.PathLike | None) -> Any:
    """SB3's logger writing ``out/progress.csv`` and, with ``tensorboard``, TensorBoard
    events in ``tensorboard/ALGO_N`` (N: the next free run number, SB3's convention).

    Raises:
        ImportError: ``tensorboard`` given but the tensorboard package is not installed.
    """
    from stable_baselines3.common.logger import Logger, make_output_format
    from stable_baselines3.common.utils import get_latest_run_id

    formats = [make_output_format("csv", str(out))]
    if tensorboard is not None:
        if importlib.util.find_spec("tensorboard") is None:
            raise ImportError("--tensorboard needs the tensorboard package: pip install tensorboard")
        name = algo.upper()
        run = Path(tensorboard) / f"{name}_{get_latest_run_id(str(tensorboard), name) + 1}"
        formats.append(make_output_format("tensorboard", str(run)))
    return Logger(folder=str(out), output_formats=formats)


def _write_settings(s: TrainSettings, out: Path) -> None:
    import stable_baselines3
    import torch

    record = {"settings": {**dataclasses.asdict(s), "hyperparams": dict(s.hyperparams)},
              "env_id": riskmpc.envs.ENV_ID,
              "features": "riskmpc.agents.rl.features.policy_features",
              "versions": {"python": platform.python_version(), "numpy": np.__version__,
                           "gymnasium": gym.__version__, "torch": torch.__version__,
                           "stable_baselines3": stable_baselines3.__version__}}
    (out / "settings.json").write_text(json.dumps(record, indent=2) + "\n")


def plot_curve(csv_path: Path, png_path: Path) -> None:
    """Draw ``curve.csv`` (mean cost and success rate vs. steps) into ``png_path``."""
    try:
        import matplotlib
    except ImportError as exc:
        raise ImportError('the learning-curve PNG needs matplotlib: pip install "riskmpc[report]"') from exc

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    steps = [int(r["timesteps"]) for r in rows]
    fig, (ax_cost, ax_succ) = plt.subplots(2, 1, sharex=True, figsize=(6, 5))
    ax_cost.plot(steps, [float(r["mean_cost"]) for r in rows], marker=".")
    ax_cost.set_ylabel("mean total cost (100 steps)")
    ax_cost.set_yscale("log")
    ax_succ.plot(steps, [float(r["success_rate"]) for r in rows], marker=".", color="tab:green")
    ax_succ.set_ylabel("swing-up success rate")
    ax_succ.set_ylim(-0.05, 1.05)
    ax_succ.set_xlabel("training steps")
    fig.suptitle("RL baseline on riskmpc/HiddenCartPole-v0 (theta from the prior)")
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def train(settings: TrainSettings, out: str | os.PathLike, *, evaluate: EvaluateFn,
          progress: bool = True, tensorboard: str | os.PathLike | None = None,
          log: Callable[[str], None] | None = None) -> Path:
    """Train ``settings.algo`` and write the run into directory ``out``; returns ``out/model.zip``.

    Every ``settings.eval_every`` steps (and at the end) the deterministic policy is scored
    by ``evaluate(act, settings.eval_seeds)``, checkpointed, recorded in SB3's logger
    (``eval/mean_cost``, ``eval/success_rate``) and passed to ``log`` as one line.
    ``progress``: SB3's progress bar, when stderr is a terminal (and rich is installed).
    ``tensorboard``: the folder of TensorBoard runs (see :func:`make_logger`).
    """
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    import_sb3()
    torch.set_num_threads(1)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    logger = make_logger(out, settings.algo, tensorboard)
    _write_settings(settings, out)
    csv_path = out / "curve.csv"
    with open(csv_path, "w", newline="") as fh:
        csv.writer(fh).writerow(CURVE_FIELDS)

    def env_factory(i: int) -> Callable[[], gym.Env]:
        return lambda: make_training_env(settings.reward_scale, settings.back_swing,
                                         settings.violation_cost, str(out / str(i)))

    venv = DummyVecEnv([env_factory(i) for i in range(settings.n_envs)])
    venv.seed(settings.seed)
    model = make_model(settings, venv)
    model.set_logger(logger)
    start = time.perf_counter()
    best = (-1.0, -math.inf)  # (success rate, -mean cost)
    last_eval = -1

    def evaluate_and_save(timesteps: int) -> None:
        nonlocal best, last_eval
        if timesteps == last_eval:
            return
        last_eval = timesteps
        m = evaluate(
            lambda x: model.predict(policy_features(x), deterministic=True)[0], settings.eval_seeds)
        row = (timesteps, round(time.perf_counter() - start, 1), float(np.mean(m["total_cost"])),
               float(np.std(m["total_cost"])), float(np.mean(m["success"])),
               float(np.mean(m["tracking_error"])), float(np.mean(m["violations"])))
        with open(csv_path, "a", newline="") as fh:
            csv.writer(fh).writerow(row)
        model.logger.record("eval/mean_cost", row[2])
        model.logger.record("eval/success_rate", row[4])
        model.save(out / "model.zip")
        score = (row[4], -row[2])
        if score > best:
            best = score
            model.save(out / "best_model.zip")
        if log is not None:
            log(f"{timesteps}/{settings.timesteps} steps, {row[1]:.0f} s: mean cost "
                f"{row[2]:.0f}, success {row[4]:.2f} (best: {-best[1]:.0f}, {best[0]:.2f})")
        try:
            plot_curve(csv_path, out / "curve.png")
        except ImportError as exc:  # the CSV is the record; the PNG is a convenience
            warnings.warn(f"{exc}; curve.png not written", stacklevel=2)

    class Periodic(BaseCallback):
        def _on_training_start(self) -> None:
            self.next_eval = settings.eval_every

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next_eval:
                self.next_eval += settings.eval_every
                evaluate_and_save(self.num_timesteps)
            return True

    bar = progress and sys.stderr.isatty() and importlib.util.find_spec("rich") is not None
    try:
        model.learn(total_timesteps=settings.timesteps, callback=Periodic(), progress_bar=bar)
        evaluate_and_save(model.num_timesteps)
    finally:
        venv.close()
        logger.close()
    return out / "model.zip"
