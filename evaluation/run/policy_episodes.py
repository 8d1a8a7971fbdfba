"""Episodes of a bare policy on ``riskmpc/HiddenCartPole-v0``, scored by the harness's metrics.

Used by ``riskmpc train-rl`` (injected into :func:`riskmpc.agents.rl.training.train` as its
``evaluate`` callback), by ``benchmarks/eval_rl.py`` and by the RL tests: anything that has
an ``act(state) -> force`` callable rather than a registered agent and a preset.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, cast

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

import riskmpc.envs
from riskmpc.evaluation.analysis.metrics import episode_metrics
from riskmpc.evaluation.results.trajectory import TrajectoryRecorder
from riskmpc.evaluation.run.rollout import PolicyAgent, run_episode

#: The per-episode metrics :func:`evaluate_episodes` returns.
EPISODE_KEYS = ("total_cost", "tracking_error", "violations", "success")


def evaluate_episodes(act: Callable[[NDArray[np.float64]], Any], seeds: Sequence[int],
                      reset: Callable[[NDArray[np.float64], int | None], None] | None = None
                      ) -> dict[str, NDArray[np.float64]]:
    """Run one episode of ``riskmpc/HiddenCartPole-v0`` per reset seed (theta from the prior).

    The episodes run in the harness's one loop (:func:`~riskmpc.evaluation.run.rollout.run_episode`,
    the policy wrapped as a :class:`~riskmpc.evaluation.run.rollout.PolicyAgent`); the
    metrics are the harness's (:func:`riskmpc.evaluation.analysis.metrics.episode_metrics`),
    computed on the env's true cost, whatever reward the policy was trained on.

    Args:
        act: state ``(4,)`` -> force [N].
        seeds: env reset seeds.
        reset: optional ``reset(first_state, seed)`` called at the start of each episode.

    Returns:
        Per-episode arrays ``(len(seeds),)`` of ``total_cost``, ``tracking_error``
        [rad^2], ``violations`` [steps] and ``success`` (see the metrics module).
    """
    env = gym.make(riskmpc.envs.ENV_ID)
    cartpole = cast(riskmpc.envs.HiddenCartPoleEnv, env.unwrapped)
    agent = PolicyAgent(act, reset)
    rows = []
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        recorder = TrajectoryRecorder(obs, cartpole.hidden_params.as_array())
        run_episode(env, agent, obs, seed=int(seed), observers=[
            lambda step, recorder=recorder: recorder.add(state=step.next_observation, info=step.info,
                                      diagnostics={}, act_time=step.act_time, step_time=0.0,
                                      theta=cartpole.hidden_params.as_array())])
        metrics = episode_metrics(recorder.finish(covered=None), cartpole.model.dt)
        rows.append([metrics[k] for k in EPISODE_KEYS])
    env.close()
    return dict(zip(EPISODE_KEYS, np.array(rows).T, strict=False))
