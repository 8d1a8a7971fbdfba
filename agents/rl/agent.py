"""The ``sac`` agent: a SAC policy trained with theta re-drawn from the prior every episode."""

from __future__ import annotations

import dataclasses
import functools
import os
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from riskmpc.agents.base import BaseAgent, ConfigError
from riskmpc.agents.diagnostics import Diagnostics
from riskmpc.agents.rl.features import policy_features
from riskmpc.agents.rl.policy_archive import NumpyActor, read_policy_arrays
from riskmpc.envs.model import CartPoleModel

SHIPPED_POLICY = "policies/sac_hidden_cartpole.zip"


def shipped_policy_path() -> Path:
    """Path of the SAC policy shipped inside the package."""
    return Path(str(resources.files("riskmpc.agents.rl").joinpath(SHIPPED_POLICY)))


@functools.lru_cache(maxsize=8)
def _load_actor(path: str, mtime_ns: int, size: int) -> NumpyActor:
    """The actor of the SB3 archive ``path``, read once per process and file version
    (an evaluation builds one agent per episode)."""
    arrays = read_policy_arrays(path)
    bad = sorted(k for k, a in arrays.items() if a.dtype.kind == "f" and not np.isfinite(a).all())
    if bad:
        raise ValueError(f"{path}: weights {bad[:3]} are not finite (NaN or inf)")
    return NumpyActor(arrays, n_actions=1, source=path)


class SACAgent(BaseAgent):
    """Soft actor-critic policy ``u = pi(features(x))``, memoryless (no estimator).

    Loaded weights-only (see :mod:`riskmpc.agents.rl.policy_archive`), so a crafted archive
    cannot run code, and without torch or stable-baselines3 (training needs the ``rl``
    extra, acting does not). Inference is a NumPy forward pass of the actor.
    """

    name = "sac"

    @dataclasses.dataclass(frozen=True)
    class Config:
        """``path``: SB3 ``.zip`` of a SAC model (None = the shipped policy).
        ``deterministic``: apply the mean action (True) or sample from the squashed
        Gaussian policy with the generator seeded by ``reset(seed=...)`` (False)."""

        path: str | None = None
        deterministic: bool = True

        def __post_init__(self) -> None:
            if self.path is not None and not isinstance(self.path, (str, os.PathLike)):
                raise ValueError(f"path must be a file path or None, got {self.path!r}")
            if not isinstance(self.deterministic, bool):
                raise ValueError(f"deterministic must be True or False, got {self.deterministic!r}")

    def __init__(self, model: CartPoleModel, **config: Any) -> None:
        super().__init__(model, **config)
        self.policy_path = Path(self.config.path) if self.config.path is not None else shipped_policy_path()
        if not self.policy_path.is_file():  # a ConfigError: bad input, refused before a run
            raise ConfigError(f"agent 'sac': path: no policy file at {self.policy_path}; give "
                              "path= an SB3 .zip written by `riskmpc train-rl`")
        stat = self.policy_path.stat()
        try:
            self._actor = _load_actor(str(self.policy_path.resolve()), stat.st_mtime_ns,
                                      stat.st_size)
        except ValueError as exc:
            raise ConfigError(f"agent 'sac': path: {exc}") from None
        self._rng = np.random.default_rng()

    def _reset(self, observation: NDArray[np.float64], seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _act(self, observation: NDArray[np.float64]) -> float:
        mean, log_std = self._actor(policy_features(observation))
        pre = float(mean[0])
        if not self.config.deterministic:
            pre += float(np.exp(log_std[0])) * float(self._rng.standard_normal())
        return self.model.force_bound * float(np.tanh(pre))

    def diagnostics(self) -> Diagnostics:
        """The policy file and whether the mean action is applied (no estimator)."""
        return {"policy_path": str(self.policy_path), "deterministic": self.config.deterministic}
