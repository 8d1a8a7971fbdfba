"""Agents that act with a policy trained by stable-baselines3: ``sac`` (registered, with a
shipped policy), and the TD3 and PPO policies that ``riskmpc train-rl --algo`` writes."""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from riskmpc.agents.base import BaseAgent, ConfigError
from riskmpc.agents.diagnostics import Diagnostics
from riskmpc.agents.rl.actors import NumpyActor
from riskmpc.agents.rl.features import policy_features
from riskmpc.agents.rl.policy_archive import read_policy_arrays, read_policy_settings
from riskmpc.envs.model import CartPoleModel

SHIPPED_POLICY = "policies/sac_hidden_cartpole.zip"


def shipped_policy_path() -> Path:
    """Path of the SAC policy shipped inside the package."""
    return Path(str(resources.files("riskmpc.agents.rl").joinpath(SHIPPED_POLICY)))


@functools.lru_cache(maxsize=8)
def _load_actor(path: str, mtime_ns: int, size: int, algo: str) -> NumpyActor:
    """The ``algo`` actor of the SB3 archive ``path``, read once per process and file
    version (an evaluation builds one agent per episode); non-finite weights are refused."""
    settings = read_policy_settings(path)
    if settings["use_sde"]:
        raise ValueError(f"{path}: gSDE policies are not supported; train with SB3's default "
                         "(use_sde=False), as `riskmpc train-rl` does")
    arrays = read_policy_arrays(path)
    bad = sorted(k for k, a in arrays.items() if a.dtype.kind == "f" and not np.isfinite(a).all())
    if bad:
        raise ValueError(f"{path}: weights {bad[:3]} are not finite (NaN or inf)")
    return NumpyActor(arrays, algo, n_actions=1, activation=settings["activation"], source=path)


class PolicyAgent(BaseAgent):
    """A policy trained by SB3 (``riskmpc train-rl``), ``u = pi(features(x))``, memoryless
    (no estimator); :class:`SACAgent`, :class:`TD3Agent`, :class:`PPOAgent` set ``algo``.

    Loaded weights-only (see :mod:`riskmpc.agents.rl.policy_archive`), so a crafted archive
    cannot run code, and without torch or stable-baselines3 (training needs the ``rl``
    extra, acting does not). Inference is a NumPy forward pass of the actor
    (:class:`~riskmpc.agents.rl.actors.NumpyActor`), mapped to a force as SB3's
    ``predict`` does: SAC and TD3 squash into the force bound, PPO's Gaussian is clipped.
    """

    name = "policy"
    #: the SB3 algorithm whose archives this agent loads
    algo: ClassVar[str] = "sac"

    @dataclasses.dataclass(frozen=True)
    class Config:
        """``path``: the SB3 ``.zip`` of the policy (None: the shipped SAC policy; the
        other algorithms need one). ``deterministic``: apply the mean action (True) or
        sample from the policy's Gaussian with the generator seeded by
        ``reset(seed=...)`` (False; TD3 is deterministic either way)."""

        path: str | None = None
        deterministic: bool = True

        def __post_init__(self) -> None:
            if self.path is not None and not isinstance(self.path, (str, os.PathLike)):
                raise ValueError(f"path must be a file path or None, got {self.path!r}")
            if not isinstance(self.deterministic, bool):
                raise ValueError(f"deterministic must be True or False, got {self.deterministic!r}")

    def __init__(self, model: CartPoleModel, **config: Any) -> None:
        super().__init__(model, **config)
        if self.config.path is None and self.algo != "sac":
            raise ConfigError(f"agent {self.name!r} needs path= the .zip of a policy trained "
                              f"by `riskmpc train-rl --algo {self.algo}` (OUT/best_model.zip)")
        self.policy_path = Path(self.config.path) if self.config.path is not None else shipped_policy_path()
        if not self.policy_path.is_file():  # a ConfigError: bad input, refused before a run
            raise ConfigError(f"agent 'sac': path: no policy file at {self.policy_path}; give "
                              "path= an SB3 .zip written by `riskmpc train-rl`")
        stat = self.policy_path.stat()
        try:
            self._actor = _load_actor(str(self.policy_path.resolve()), stat.st_mtime_ns,
                                      stat.st_size, self.algo)
        except ValueError as exc:
            raise ConfigError(f"agent {self.name!r}: path: {exc}") from None
        self._rng = np.random.default_rng()

    def _reset(self, observation: NDArray[np.float64], seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _act(self, observation: NDArray[np.float64]) -> float:
        mean, log_std = self._actor(policy_features(observation))
        pre = float(mean[0])
        if not self.config.deterministic and self.algo != "td3":
            pre += math.exp(float(log_std[0])) * float(self._rng.standard_normal())
        bound = self.model.force_bound
        if self.algo == "ppo":  # SB3 clips an unsquashed Gaussian to the action space
            return min(max(pre, -bound), bound)
        return bound * (math.tanh(pre) if self.algo == "sac" else pre)  # libm's, not NumPy's SIMD

    def diagnostics(self) -> Diagnostics:
        """The policy file and whether the mean action is applied (no estimator)."""
        return {"policy_path": str(self.policy_path), "deterministic": self.config.deterministic}


class SACAgent(PolicyAgent):
    """Soft actor-critic, trained with theta re-drawn from the prior every episode; by
    default the policy shipped in the package (registered as ``sac``)."""

    name = "sac"
    algo = "sac"


class TD3Agent(PolicyAgent):
    """TD3 (deterministic actor, tanh-squashed); needs ``path`` (``riskmpc train-rl --algo
    td3``). Not registered: a preset names it ``riskmpc.agents.rl:TD3Agent`` (docs/rl.md)."""

    name = "td3"
    algo = "td3"


class PPOAgent(PolicyAgent):
    """PPO (Gaussian policy, clipped to the force bound); needs ``path`` (``riskmpc train-rl
    --algo ppo``). Not registered: a preset names it ``riskmpc.agents.rl:PPOAgent``."""

    name = "ppo"
    algo = "ppo"


#: agent class by ``riskmpc train-rl --algo``
AGENT_CLASSES: dict[str, type[PolicyAgent]] = {"sac": SACAgent, "td3": TD3Agent, "ppo": PPOAgent}
