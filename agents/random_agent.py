"""The floor every benchmark reports: a uniformly random force."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from riskmpc.agents.base import BaseAgent


class RandomAgent(BaseAgent):
    """Force drawn uniformly from ``[-force_bound, force_bound]`` at every step.

    Its randomness comes only from the ``seed`` given to :meth:`reset`.
    """

    name = "random"

    def _reset(self, observation: NDArray[np.float64], seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _act(self, observation: NDArray[np.float64]) -> float:
        bound = self.model.force_bound
        return float(self._rng.uniform(-bound, bound))
