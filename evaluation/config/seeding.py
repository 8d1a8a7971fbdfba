"""Common random numbers: every seed of episode ``i`` comes from ``(root, i)`` alone.

Episode ``i`` of every agent sees the same true theta, the same process-noise sequence
and the same estimator seed, whatever the worker, the order or a resumption. This module
is the only place that derives seeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from riskmpc.envs.model import CartPoleModel


@dataclass(frozen=True)
class EpisodeSeeds:
    """The three independent seeds of one episode (unsigned 32-bit integers).

    Attributes:
        env: seeds ``env.reset`` and with it the process noise w.
        theta: seeds the draw of the true theta from the prior (when the preset asks for it).
        agent: seeds the agent's own randomness (``agent.reset(obs, seed=...)``).
    """

    env: int
    theta: int
    agent: int


def episode_seeds(root: int, episode: int) -> EpisodeSeeds:
    """Seeds of episode ``episode`` (>= 0) of a run with root seed ``root`` (>= 0).

    ``SeedSequence([root, episode])`` spawns three children (env, theta, agent), so the
    streams are independent of each other and of every other episode.
    """
    if int(root) < 0 or int(episode) < 0:
        raise ValueError(f"root seed and episode index must be >= 0, got {root} and {episode}")
    children = np.random.SeedSequence([int(root), int(episode)]).spawn(3)
    env, theta, agent = (int(c.generate_state(1)[0]) for c in children)
    return EpisodeSeeds(env=env, theta=theta, agent=agent)


def draw_theta(seeds: EpisodeSeeds, model: CartPoleModel) -> tuple[float, float]:
    """True ``theta = (m [kg], l [m])`` drawn from ``model``'s prior with the theta seed."""
    m, l = model.sample_prior(np.random.default_rng(seeds.theta))
    return float(m), float(l)
