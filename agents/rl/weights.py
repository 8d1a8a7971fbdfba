"""Loading an SB3 SAC policy from a ``.zip`` without unpickling anything.

An SB3 archive's ``data`` entry holds cloudpickle blobs, and unpickling runs code. We never
read it: the policy is rebuilt from *our* spaces, with the layer widths read off the weight
shapes, and only ``policy.pth`` is read, with ``torch.load(weights_only=True)``, whose
restricted unpickler accepts tensors and containers and refuses everything else.
"""

from __future__ import annotations

import io
import os
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from riskmpc.agents.rl.features import FEATURE_DIM, feature_space
from riskmpc.agents.rl.sb3 import import_sb3

WEIGHTS_ENTRY = "policy.pth"


def read_policy_state(path: str | os.PathLike) -> dict[str, Any]:
    """The tensors of ``policy.pth`` inside the SB3 archive ``path`` (nothing else is read).

    Raises:
        ValueError: not a zip, no ``policy.pth``, or ``policy.pth`` holds anything but
            tensors (e.g. a pickle that would run code).
    """
    import_sb3()
    import torch

    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            if WEIGHTS_ENTRY not in archive.namelist():
                raise ValueError(f"{path} has no {WEIGHTS_ENTRY!r}: give a model saved by "
                                 "stable-baselines3 (e.g. by `riskmpc train-rl`)")
            raw = archive.read(WEIGHTS_ENTRY)
    except (zipfile.BadZipFile, IsADirectoryError) as exc:
        raise ValueError(f"{path} is not an SB3 model archive (.zip): {exc}") from None
    try:
        state = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as exc:  # the restricted unpickler refused the content
        raise ValueError(f"refusing {path}: its {WEIGHTS_ENTRY} is not plain weights "
                         f"({type(exc).__name__}: {str(exc).splitlines()[0]}); only "
                         "tensor-only archives are loaded") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"refusing {path}: {WEIGHTS_ENTRY} is not a state dict of tensors")
    return state


def _hidden_widths(state: dict[str, Any], prefix: str) -> list[int]:
    pattern = re.compile(rf"^{re.escape(prefix)}(\d+)\.weight$")
    layers = sorted((int(m.group(1)), k) for k in state if (m := pattern.match(k)))
    return [int(state[k].shape[0]) for _, k in layers]


def build_sac_policy(state: dict[str, Any], action_space: spaces.Box, source: str = "model") -> Any:
    """A ``SACPolicy`` for our feature space and ``action_space``, holding the weights ``state``.

    Raises:
        ValueError: the weights are not a SAC policy, or their input/output sizes do not
            match the features ``(6,)`` and the action space ``(1,)``.
    """
    from stable_baselines3.sac.policies import SACPolicy

    if "actor.latent_pi.0.weight" not in state or "actor.mu.weight" not in state:
        raise ValueError(f"{source} is not a SAC policy (no actor.latent_pi / actor.mu weights); "
                         "the 'sac' agent loads models trained with --algo sac")
    n_in = int(state["actor.latent_pi.0.weight"].shape[1])
    n_out = int(state["actor.mu.weight"].shape[0])
    if (n_in, n_out) != (FEATURE_DIM, action_space.shape[0]):
        raise ValueError(f"{source} does not fit this environment: it maps {n_in} observations "
                         f"to {n_out} actions, but the cart-pole policy maps the {FEATURE_DIM} "
                         f"features of riskmpc.agents.rl.features.policy_features to "
                         f"{action_space.shape[0]} force; retrain it with `riskmpc train-rl`")
    net_arch = {"pi": _hidden_widths(state, "actor.latent_pi."),
                "qf": _hidden_widths(state, "critic.qf0.")[:-1]}
    policy = SACPolicy(feature_space(), action_space, lambda _: 0.0, net_arch=net_arch)
    try:
        policy.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{source} has weights that do not fit a SAC policy with hidden "
                         f"layers {net_arch}: {str(exc).splitlines()[0]}") from None
    policy.set_training_mode(False)
    return policy


def force_space(force_bound: float) -> spaces.Box:
    """The env's action space ``Box(-force_bound, force_bound, (1,), float32)``."""
    bound = np.float32(force_bound)
    return spaces.Box(-bound, bound, shape=(1,), dtype=np.float32)


class NumpyActor:
    """The SAC actor's forward pass in NumPy (float64): ~10x faster than torch for one state.

    Built from an SB3 ``Actor`` whose hidden layers are Linear + ReLU (SB3's default).
    """

    def __init__(self, actor: Any) -> None:
        import torch.nn as nn
        from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN

        if actor.use_sde:
            raise ValueError("gSDE actors are not supported; train with SB3's default "
                             "(use_sde=False), as `riskmpc train-rl` does")
        self.hidden: list[tuple[np.ndarray, np.ndarray]] = []
        for module in actor.latent_pi:
            if isinstance(module, nn.Linear):
                self.hidden.append(_numpy_layer(module))
            elif not isinstance(module, nn.ReLU):
                raise ValueError(f"unsupported actor layer {module!r}: hidden layers must be "
                                 "Linear + ReLU (SB3's default activation)")
        self.mu, self.log_std = _numpy_layer(actor.mu), _numpy_layer(actor.log_std)
        self.log_std_bounds = (float(LOG_STD_MIN), float(LOG_STD_MAX))

    def __call__(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(mean, log_std)`` of the pre-tanh Gaussian, each ``(1,)``, for ``features (6,)``."""
        h = np.asarray(features, dtype=np.float64)
        for w, b in self.hidden:
            h = np.maximum(w @ h + b, 0.0)
        log_std = np.clip(self.log_std[0] @ h + self.log_std[1], *self.log_std_bounds)
        return self.mu[0] @ h + self.mu[1], log_std


def _numpy_layer(linear: Any) -> tuple[np.ndarray, np.ndarray]:
    return (linear.weight.detach().numpy().astype(np.float64),
            linear.bias.detach().numpy().astype(np.float64))
