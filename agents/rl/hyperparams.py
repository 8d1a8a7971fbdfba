"""rl-baselines3-zoo hyperparameter files for ``riskmpc train-rl --hyperparams FILE``.

The file is rl-zoo's YAML: the env id, then its hyperparameters by rl-zoo's keys::

    riskmpc/HiddenCartPole-v0:
      n_timesteps: !!float 2e4
      policy: 'MlpPolicy'
      n_envs: 4
      n_steps: 256
      learning_rate: lin_3e-4          # rl-zoo's linear schedule, from 3e-4 down to 0
      policy_kwargs: "dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh)"

``n_timesteps``, ``n_envs`` and ``policy`` (``MlpPolicy`` only: the policy reads the six
features of :func:`~riskmpc.agents.rl.features.policy_features`) are read by ``train-rl``;
``noise_type``/``noise_std`` make TD3/SAC's ``action_noise`` as in rl-zoo; ``lin_X``
schedules for ``learning_rate``, ``clip_range`` and ``clip_range_vf``; ``policy_kwargs``
is rl-zoo's Python expression, read here by a parser that accepts only literals,
``dict(...)`` and ``nn.<Activation>`` (it runs no code). Every other key goes to the SB3
algorithm's constructor (an unknown one is an error naming it). rl-zoo's keys that change
the observations or the env (``normalize``, ``frame_stack``, ``env_wrapper``, ...) are
refused: the harness evaluates the policy on the bare environment's features.
"""

from __future__ import annotations

import ast
import os
from collections.abc import Mapping
from typing import Any

#: rl-zoo keys ``train-rl`` reads itself (not passed to the algorithm)
TRAIN_KEYS = ("n_timesteps", "n_envs", "policy")
#: rl-zoo keys refused, with why
REFUSED = {
    "normalize": "VecNormalize statistics are not part of the policy the harness loads",
    "frame_stack": "the harness feeds the policy one observation",
    "env_wrapper": "the harness evaluates the bare environment",
    "vec_env_wrapper": "the harness evaluates the bare environment",
    "env_kwargs": "the environment's settings come from the evaluation preset",
    "callback": "train-rl's own callback evaluates and checkpoints",
    "monitor_kwargs": "train-rl writes the Monitor CSV itself",
    "use_sde": "gSDE policies are not loaded by the harness",
    "replay_buffer_class": "only SB3's default replay buffer is supported",
}
SCHEDULE_KEYS = ("learning_rate", "clip_range", "clip_range_vf")


class HyperparamsError(ValueError):
    """A hyperparameter file that cannot be used; the message names the file and the key."""


def read_hyperparams(path: str | os.PathLike, env_id: str) -> dict[str, Any]:
    """The hyperparameters for ``env_id`` in the rl-zoo YAML file ``path``, checked (raw
    values: JSON-able, as ``settings.json`` records them).

    Raises:
        HyperparamsError: not YAML, no ``env_id`` entry, a refused key or a bad value.
        ImportError: PyYAML is not installed (it is in the ``rl`` extra).
    """
    try:
        import yaml
    except ImportError as exc:
        raise ImportError('--hyperparams needs PyYAML, in the rl extra: pip install '
                          '"riskmpc[rl]"') from exc
    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except yaml.YAMLError as exc:
        raise HyperparamsError(f"{path} is not YAML: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict) or env_id not in data:
        raise HyperparamsError(f"{path} has no entry {env_id!r}: rl-zoo's format is the env id, "
                               "then its hyperparameters (see docs/rl.md)")
    section = data[env_id]
    if not isinstance(section, dict) or not all(isinstance(k, str) for k in section):
        raise HyperparamsError(f"{path}: {env_id!r} must map hyperparameter names to values")
    for key, why in REFUSED.items():
        if key in section and section[key] not in (None, False):
            raise HyperparamsError(f"{path}: {key!r} is not supported ({why})")
    if section.get("policy", "MlpPolicy") != "MlpPolicy":
        raise HyperparamsError(f"{path}: policy must be 'MlpPolicy', got {section['policy']!r}")
    if isinstance(section.get("policy_kwargs"), str):
        parse_policy_kwargs(section["policy_kwargs"], str(path))  # checked now, built later
    return {k: v for k, v in section.items() if not (k in REFUSED and v in (None, False))}


class LinearSchedule:
    """rl-zoo's ``lin_X``: ``X * progress_remaining`` (X at the start, 0 at the end)."""

    def __init__(self, initial: float) -> None:
        self.initial = float(initial)

    def __call__(self, progress_remaining: float) -> float:
        return progress_remaining * self.initial

    def __repr__(self) -> str:
        return f"lin_{self.initial:g}"


def algorithm_kwargs(hyperparams: Mapping[str, Any], n_actions: int, source: str = "file"
                     ) -> dict[str, Any]:
    """SB3 constructor keyword arguments from rl-zoo ``hyperparams`` (see the module
    docstring): schedules, ``policy_kwargs``, ``train_freq`` and the action noise built."""
    kwargs = {k: v for k, v in hyperparams.items() if k not in TRAIN_KEYS}
    for key in SCHEDULE_KEYS:
        value = kwargs.get(key)
        if isinstance(value, str):
            kind, _, initial = value.partition("_")
            try:
                kwargs[key] = LinearSchedule(float(initial))
            except ValueError:
                kind = ""
            if kind != "lin":
                raise HyperparamsError(f"{source}: {key}: {value!r} is not a schedule; give a "
                                       "number or lin_<initial value>")
    if isinstance(kwargs.get("policy_kwargs"), str):
        kwargs["policy_kwargs"] = parse_policy_kwargs(kwargs["policy_kwargs"], source)
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    noise_type, noise_std = kwargs.pop("noise_type", None), kwargs.pop("noise_std", None)
    if noise_type is not None:
        import numpy as np
        from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

        noises = {"normal": NormalActionNoise, "ornstein-uhlenbeck": OrnsteinUhlenbeckActionNoise}
        if str(noise_type).strip() not in noises or not isinstance(noise_std, (int, float)):
            raise HyperparamsError(f"{source}: noise_type must be one of {sorted(noises)} with "
                                   f"a number noise_std, got {noise_type!r}, {noise_std!r}")
        kwargs["action_noise"] = noises[str(noise_type).strip()](
            mean=np.zeros(n_actions), sigma=float(noise_std) * np.ones(n_actions))
    return kwargs


def parse_policy_kwargs(text: str, source: str = "file") -> dict[str, Any]:
    """rl-zoo's ``policy_kwargs`` string (``"dict(net_arch=[64, 64], activation_fn=nn.ReLU)"``)
    as a dict, without running it: literals, lists, dicts, ``dict(...)`` calls and
    ``nn.<Name>`` / ``th.nn.<Name>`` / ``torch.nn.<Name>`` (a ``torch.nn`` class)."""
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise HyperparamsError(f"{source}: policy_kwargs is not an expression: {exc.msg}") from None
    value = _value(tree.body, source)
    if not isinstance(value, dict):
        raise HyperparamsError(f"{source}: policy_kwargs must be a dict, got {text!r}")
    return value


def _value(node: ast.AST, source: str) -> Any:
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        return -_value(node.operand, source)
    if isinstance(node, (ast.List, ast.Tuple)):
        items = [_value(e, source) for e in node.elts]
        return items if isinstance(node, ast.List) else tuple(items)
    if isinstance(node, ast.Dict) and all(k is not None for k in node.keys):
        return {_value(k, source): _value(v, source) for k, v in zip(node.keys, node.values, strict=True)
                if k is not None}
    if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict"
            and not node.args and all(k.arg for k in node.keywords)):
        return {k.arg: _value(k.value, source) for k in node.keywords}
    dotted = _dotted(node)
    if dotted is not None and dotted.rsplit(".", 1)[0] in ("nn", "th.nn", "torch.nn"):
        import torch.nn

        cls = getattr(torch.nn, dotted.rsplit(".", 1)[1], None)
        if isinstance(cls, type):
            return cls
    raise HyperparamsError(f"{source}: policy_kwargs may hold literals, dict(...) and "
                           f"nn.<Class> only, not {ast.unparse(node)!r}")


def _dotted(node: ast.AST) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        base = _dotted(node.value)
        return None if base is None else f"{base}.{node.attr}"
    return None
