"""The actors of SB3's SAC, TD3 and PPO policies as NumPy forward passes (float64).

Each reads the weights of an SB3 archive (:func:`~riskmpc.agents.rl.policy_archive.
read_policy_arrays`, weights only) by SB3's parameter names, checks them against our
``(6,)`` features and ``(1,)`` force, and maps ``features (6,)`` to the policy's output:

========  ==============================================  ==============================
algo      SB3 weights                                     output
========  ==============================================  ==============================
``sac``   ``actor.latent_pi.{i}``, ``actor.mu``,          ``(mean, log_std)`` of the
          ``actor.log_std``                               pre-tanh Gaussian
``td3``   ``actor.mu.{i}`` (the last one linear, tanh)    action in ``[-1, 1]``
``ppo``   ``mlp_extractor.policy_net.{i}``,               ``(mean, log_std)`` of the
          ``action_net``, ``log_std``                     Gaussian (clipped by the caller)
========  ==============================================  ==============================

Hidden layers are Linear + the archive's activation function (SB3's defaults: ReLU for
SAC and TD3, Tanh for PPO; ``policy_kwargs.activation_fn`` when it was set).
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
from numpy.typing import NDArray

from riskmpc.agents.rl.features import FEATURE_DIM
from riskmpc.jit import jit

#: SB3's clamp of the SAC actor's log standard deviation (``sac.policies.LOG_STD_MIN/MAX``).
LOG_STD_BOUNDS = (-20.0, 2.0)

Array = NDArray[np.float64]

#: ``torch.nn`` activation class name -> its code in :func:`dense` (torch's default parameters)
ACTIVATIONS: dict[str, int] = {"ReLU": 1, "Tanh": 2, "ELU": 3, "LeakyReLU": 4, "SiLU": 5}


@jit
def dense(w, h, b, activation):
    """``act(w @ h + b)`` for ``w (n, k)``, ``h (k,)``, ``b (n,)``: each dot product summed
    in index order and the activations from libm (no BLAS, no NumPy SIMD loops: the same
    numbers on every x86-64 CPU with FMA). ``activation``: 0 none, else
    :data:`ACTIVATIONS`' codes."""
    out = np.empty(w.shape[0])
    for i in range(w.shape[0]):
        total = 0.0
        for j in range(w.shape[1]):
            total += w[i, j] * h[j]
        v = total + b[i]
        if activation == 1:
            v = max(v, 0.0)
        elif activation == 2:
            v = math.tanh(v)
        elif activation == 3:
            v = v if v > 0.0 else math.expm1(v)
        elif activation == 4:
            v = v if v > 0.0 else 0.01 * v
        elif activation == 5:
            v = v / (1.0 + math.exp(-v))
        out[i] = v
    return out
#: SB3's default ``activation_fn`` per algorithm
DEFAULT_ACTIVATION = {"sac": "ReLU", "td3": "ReLU", "ppo": "Tanh"}
#: the weight that marks each algorithm's actor
MARKER = {"sac": "actor.latent_pi.0.weight", "td3": "actor.mu.0.weight",
          "ppo": "action_net.weight"}

Layer = tuple[Array, Array]


def layer_keys(state: dict[str, Any], prefix: str) -> list[str]:
    """``prefix{i}.weight`` keys in layer order ``i``."""
    pattern = re.compile(rf"^{re.escape(prefix)}(\d+)\.weight$")
    layers = sorted((int(m.group(1)), k) for k in state if (m := pattern.match(k)))
    return [k for _, k in layers]


def algo_of(state: dict[str, Any]) -> str | None:
    """The algorithm whose actor ``state`` holds (``sac``, ``td3``, ``ppo``), or None."""
    return next((algo for algo, key in MARKER.items() if key in state), None)


def _layer(state: dict[str, Any], prefix: str) -> Layer:
    return (np.asarray(state[f"{prefix}weight"], dtype=np.float64),
            np.asarray(state[f"{prefix}bias"], dtype=np.float64))


def _check_chain(layers: list[Layer], source: str) -> None:
    """Raise ``ValueError`` unless the layers chain from the ``(6,)`` features (each
    input width equals the previous output width)."""
    width = FEATURE_DIM
    for w, b in layers:
        if w.ndim != 2 or w.shape[1] != width or b.shape != w.shape[:1]:
            raise ValueError(f"{source} has weights that do not fit a policy on the "
                             f"{FEATURE_DIM} cart-pole features: a layer of shape {w.shape} "
                             f"(bias {b.shape}) after width {width}")
        width = w.shape[0]


def _check_io(algo: str, n_in: int, n_out: int, n_actions: int, source: str) -> None:
    if (n_in, n_out) != (FEATURE_DIM, n_actions):
        raise ValueError(f"{source} does not fit this environment: it maps {n_in} observations "
                         f"to {n_out} actions, but the cart-pole policy maps the {FEATURE_DIM} "
                         f"features of riskmpc.agents.rl.features.policy_features to "
                         f"{n_actions} force; retrain it with `riskmpc train-rl --algo {algo}`")


class NumpyActor:
    """An SB3 actor of ``algo`` (``sac``, ``td3`` or ``ppo``) as a NumPy forward pass:
    no torch needed, and faster than torch's for one state (docs/performance.md).

    Args:
        state: policy weights by SB3's names (arrays or tensors), see the module table.
        algo: the algorithm the weights must come from.
        n_actions: forces the policy must output (1).
        activation: ``torch.nn`` class name of the hidden layers' activation (None: SB3's
            default for ``algo``), see :data:`ACTIVATIONS`.
        source: names the weights in error messages.

    Raises:
        ValueError: the weights are not ``algo``'s actor, do not fit the features and the
            force, or need an activation we do not have.
    """

    def __init__(self, state: dict[str, Any], algo: str = "sac", n_actions: int = 1,
                 activation: str | None = None, source: str = "model") -> None:
        if algo not in MARKER:
            raise ValueError(f"unknown algorithm {algo!r}; choose one of {sorted(MARKER)}")
        found = algo_of(state)
        if found != algo:
            what = (f"a {found.upper()} policy, which riskmpc.agents.rl:{found.upper()}Agent "
                    "loads" if found else "no SB3 actor we know")
            raise ValueError(f"{source} is not a {algo.upper()} policy (it holds {what}); "
                             f"train one with `riskmpc train-rl --algo {algo}`")
        name = activation or DEFAULT_ACTIVATION[algo]
        if name not in ACTIVATIONS:
            raise ValueError(f"{source} uses activation {name}; supported: {sorted(ACTIVATIONS)}")
        self.algo, self.activation = algo, ACTIVATIONS[name]
        self.log_std_bounds = LOG_STD_BOUNDS
        if algo == "sac":
            if "actor.log_std.weight" not in state:
                raise ValueError(f"{source}: gSDE actors are not supported; train with SB3's "
                                 "default (use_sde=False), as `riskmpc train-rl` does")
            self.hidden = [_layer(state, k[:-len("weight")])
                           for k in layer_keys(state, "actor.latent_pi.")]
            heads = [_layer(state, "actor.mu."), _layer(state, "actor.log_std.")]
        elif algo == "td3":
            layers = [_layer(state, k[:-len("weight")]) for k in layer_keys(state, "actor.mu.")]
            self.hidden, heads = layers[:-1], layers[-1:]
        else:
            self.hidden = [_layer(state, k[:-len("weight")])
                           for k in layer_keys(state, "mlp_extractor.policy_net.")]
            heads = [_layer(state, "action_net.")]
            self.ppo_log_std = np.asarray(state["log_std"], dtype=np.float64).reshape(-1)
        self.heads = heads
        n_in = int(self.hidden[0][0].shape[1]) if self.hidden else int(heads[0][0].shape[1])
        _check_io(algo, n_in, int(heads[0][0].shape[0]), n_actions, source)
        _check_chain(self.hidden + heads[:1], source)
        if algo == "sac":
            _check_chain(self.hidden + heads[1:], source)

    def latent(self, features: NDArray[Any]) -> Array:
        """The last hidden layer's output for ``features (6,)``."""
        h = np.asarray(features, dtype=np.float64)
        for w, b in self.hidden:
            h = dense(w, h, b, self.activation)
        return h

    def __call__(self, features: NDArray[Any]) -> tuple[Array, Array]:
        """``(mean, log_std)``, each ``(1,)``: of the pre-tanh Gaussian (SAC), of the
        Gaussian (PPO); for TD3 the action in ``[-1, 1]`` and ``-inf`` (deterministic)."""
        h = self.latent(features)
        (w, b) = self.heads[0]
        out = dense(w, h, b, 0)
        if self.algo == "sac":
            w_std, b_std = self.heads[1]
            return out, np.clip(dense(w_std, h, b_std, 0), *self.log_std_bounds)
        if self.algo == "td3":
            return dense(w, h, b, 2), np.full_like(out, -np.inf)
        return out, self.ppo_log_std
