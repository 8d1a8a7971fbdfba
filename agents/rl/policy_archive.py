"""Loading an SB3 SAC policy from a ``.zip`` without unpickling anything, and without torch.

An SB3 archive's ``data`` entry holds cloudpickle blobs, and unpickling runs code. We never
read it: only ``policy.pth`` is read, a ``torch.save`` archive (a zip of ``data.pkl`` and
one raw little-endian buffer per tensor storage). Its ``data.pkl`` is read by a restricted
unpickler that knows exactly four globals (``collections.OrderedDict``, torch's tensor
rebuild function, its typed storages, and nothing else) and builds NumPy arrays from the
raw buffers, so a crafted archive cannot run code, and loading needs neither torch nor
stable-baselines3 (no evaluation worker imports torch; the actor's forward pass is NumPy
anyway). The layer widths are read off the weight shapes and checked against
*our* feature and action spaces. :func:`read_policy_state` gives the same weights as torch
tensors, for an SB3 ``SACPolicy`` (:func:`build_sac_policy`, used by training tools).
"""

from __future__ import annotations

import collections
import io
import math
import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any, Literal

import numpy as np
from gymnasium import spaces

from riskmpc.agents.rl.features import FEATURE_DIM, feature_space
from riskmpc.agents.rl.sb3_import import import_sb3

WEIGHTS_ENTRY = "policy.pth"
#: SB3's clamp of the SAC actor's log standard deviation (``sac.policies.LOG_STD_MIN/MAX``).
LOG_STD_BOUNDS = (-20.0, 2.0)
_STORAGE_DTYPES = {"DoubleStorage": np.float64, "FloatStorage": np.float32,
                   "HalfStorage": np.float16, "LongStorage": np.int64, "IntStorage": np.int32,
                   "ShortStorage": np.int16, "CharStorage": np.int8, "ByteStorage": np.uint8,
                   "BoolStorage": np.bool_}


#: Largest ``policy.pth`` (and largest entry inside it) read [bytes]; the shipped policy's
#: is 0.36 MB (0.8 MB for the whole archive). Also the cap on all tensors built from it.
MAX_WEIGHTS_BYTES = 32 * 2**20


class _Storage:
    """Stands for a torch storage type in ``data.pkl``: only its dtype is kept."""

    def __init__(self, dtype: type) -> None:
        self.dtype = np.dtype(dtype)


def _read_entry(archive: zipfile.ZipFile, name: str) -> bytes:
    """Entry ``name`` of ``archive``, refused (``UnpicklingError``) if it declares or
    inflates to more than :data:`MAX_WEIGHTS_BYTES` (a zip bomb): at most that much is read."""
    info = archive.getinfo(name)
    if info.file_size > MAX_WEIGHTS_BYTES:
        raise pickle.UnpicklingError(f"{name} declares {info.file_size} bytes, more than the "
                                     f"{MAX_WEIGHTS_BYTES} a policy may hold")
    with archive.open(info) as fh:  # zipfile stops at the declared size and checks the CRC
        data = fh.read(MAX_WEIGHTS_BYTES + 1)
    if len(data) > MAX_WEIGHTS_BYTES:  # pragma: no cover - zipfile stops at file_size
        raise pickle.UnpicklingError(f"{name} inflates beyond {MAX_WEIGHTS_BYTES} bytes")
    return data


class _WeightsUnpickler(pickle.Unpickler):
    """Unpickles a state dict of tensors from a ``torch.save`` zip; refuses anything else.

    Each storage is read once, only as many bytes as it declares, and must be that large;
    each tensor is a view inside its storage (no zero stride on a dimension longer than 1,
    no more elements than the storage) and all tensors together hold at most
    :data:`MAX_WEIGHTS_BYTES`.
    """

    def __init__(self, archive: zipfile.ZipFile, prefix: str, byteorder: str) -> None:
        super().__init__(io.BytesIO(_read_entry(archive, f"{prefix}data.pkl")))
        self._archive, self._prefix = archive, prefix
        self._order: Literal["<", ">"] = "<" if byteorder == "little" else ">"
        self._storages: dict[str, np.ndarray] = {}
        self._budget = MAX_WEIGHTS_BYTES  # bytes of tensors still allowed

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return self._rebuild_tensor
        if module == "torch" and name in _STORAGE_DTYPES:
            return _Storage(_STORAGE_DTYPES[name])
        raise pickle.UnpicklingError(f"global {module}.{name} is not allowed")

    def persistent_load(self, pid: Any) -> np.ndarray:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _Storage) and isinstance(pid[2], str)
                and type(pid[4]) is int and pid[4] >= 0):
            raise pickle.UnpicklingError(f"unexpected persistent id {pid!r}")
        key, count = pid[2], pid[4]
        if key not in self._storages:
            dtype = pid[1].dtype.newbyteorder(self._order)
            name = f"{self._prefix}data/{key}"
            if name not in self._archive.NameToInfo:
                raise pickle.UnpicklingError(f"storage {key!r} is missing")
            declared = count * dtype.itemsize
            if declared > MAX_WEIGHTS_BYTES or self._archive.getinfo(name).file_size < declared:
                raise pickle.UnpicklingError(f"storage {key!r} declares {count} elements, more "
                                             "than its entry holds or a policy may have")
            raw = _read_entry(self._archive, name)[:declared]
            self._storages[key] = np.frombuffer(raw, dtype=dtype).astype(
                dtype.newbyteorder("="))
        storage = self._storages[key]
        if storage.shape[0] != count:
            raise pickle.UnpicklingError(f"storage {key!r} is used with two sizes")
        return storage

    def _rebuild_tensor(self, storage: np.ndarray, offset: int, size: tuple[int, ...],
                        stride: tuple[int, ...], *_: Any) -> np.ndarray:
        """``torch._utils._rebuild_tensor_v2`` for NumPy: a copy of the strided view."""
        if not (isinstance(storage, np.ndarray) and type(offset) is int
                and isinstance(size, tuple) and isinstance(stride, tuple)
                and len(size) == len(stride)
                and all(type(v) is int for v in (*size, *stride))):
            raise pickle.UnpicklingError("a tensor with a malformed offset, size or stride")
        if offset < 0 or any(s < 0 for s in size) or any(s < 0 for s in stride):
            raise pickle.UnpicklingError("negative tensor offset, size or stride")
        if any(n > 1 and s == 0 for n, s in zip(size, stride)):
            raise pickle.UnpicklingError("a zero stride on a dimension longer than 1 (a view "
                                         "that repeats its storage)")
        elements = math.prod(size)
        end = offset + sum((n - 1) * s for n, s in zip(size, stride)) + 1 if elements else offset
        if end > storage.shape[0] or elements > storage.shape[0]:
            raise pickle.UnpicklingError("a tensor reaches beyond its storage")
        self._budget -= elements * storage.dtype.itemsize
        if self._budget < 0:
            raise pickle.UnpicklingError(f"the tensors hold more than {MAX_WEIGHTS_BYTES} bytes")
        item = storage.dtype.itemsize
        view = np.lib.stride_tricks.as_strided(storage[offset:], shape=size,
                                               strides=tuple(s * item for s in stride))
        return view.copy()


def read_policy_arrays(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The tensors of ``policy.pth`` inside the SB3 archive ``path``, as NumPy arrays
    (nothing else is read; torch is not needed).

    Raises:
        ValueError: not a zip, a truncated or encrypted one, no ``policy.pth``, entries
            larger than :data:`MAX_WEIGHTS_BYTES`, or ``policy.pth`` holds anything but
            tensors inside their storages (e.g. a pickle that would run code).
    """
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            if WEIGHTS_ENTRY not in archive.namelist():
                raise ValueError(f"{path} has no {WEIGHTS_ENTRY!r}: give a model saved by "
                                 "stable-baselines3 (e.g. by `riskmpc train-rl`)")
            raw = _read_entry(archive, WEIGHTS_ENTRY)
    except (zipfile.BadZipFile, IsADirectoryError, EOFError, RuntimeError,
            NotImplementedError, pickle.UnpicklingError) as exc:
        raise ValueError(f"{path} is not an SB3 model archive (.zip): "
                         f"{_archive_problem(exc)}") from None
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as weights:
            pickles = [n for n in weights.namelist() if n.endswith("data.pkl")]
            if len(pickles) != 1:
                raise pickle.UnpicklingError("not a torch.save archive (no single data.pkl)")
            prefix = pickles[0][:-len("data.pkl")]
            names = set(weights.namelist())
            order = (_read_entry(weights, f"{prefix}byteorder").decode().strip()
                     if f"{prefix}byteorder" in names else "little")
            state = _WeightsUnpickler(weights, prefix, order).load()
    except Exception as exc:  # the restricted unpickler refused the content
        raise ValueError(f"refusing {path}: its {WEIGHTS_ENTRY} is not plain weights "
                         f"({type(exc).__name__}: {_archive_problem(exc)}); "
                         "only tensor-only archives are loaded") from None
    if not isinstance(state, dict) or not all(isinstance(v, np.ndarray) for v in state.values()):
        raise ValueError(f"refusing {path}: {WEIGHTS_ENTRY} is not a state dict of tensors")
    return dict(state)


def _archive_problem(exc: BaseException) -> str:
    """The first line of ``exc``'s message, saying so for an encrypted or a truncated
    (or otherwise damaged) archive."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if isinstance(exc, RuntimeError) and "encrypted" in text:
        return "an entry is encrypted (password-protected archives are not supported)"
    if isinstance(exc, EOFError) or "CRC" in text:
        return f"the file is truncated or damaged ({text})"
    return text


def read_policy_state(path: str | os.PathLike) -> dict[str, Any]:
    """:func:`read_policy_arrays` as torch tensors (for :func:`build_sac_policy`)."""
    import_sb3()
    import torch

    return {k: torch.from_numpy(v) for k, v in read_policy_arrays(path).items()}


def _hidden_widths(state: dict[str, Any], prefix: str) -> list[int]:
    return [int(state[k].shape[0]) for k in _layer_keys(state, prefix)]


def _layer_keys(state: dict[str, Any], prefix: str) -> list[str]:
    """``prefix{i}.weight`` keys in layer order ``i``."""
    pattern = re.compile(rf"^{re.escape(prefix)}(\d+)\.weight$")
    layers = sorted((int(m.group(1)), k) for k in state if (m := pattern.match(k)))
    return [k for _, k in layers]


def check_sac_state(state: dict[str, Any], n_actions: int, source: str = "model") -> None:
    """Raise ``ValueError`` unless ``state`` holds a SAC actor mapping our ``(6,)`` features
    to ``n_actions`` forces."""
    if "actor.latent_pi.0.weight" not in state or "actor.mu.weight" not in state:
        raise ValueError(f"{source} is not a SAC policy (no actor.latent_pi / actor.mu weights); "
                         "the 'sac' agent loads models trained with --algo sac")
    n_in = int(state["actor.latent_pi.0.weight"].shape[1])
    n_out = int(state["actor.mu.weight"].shape[0])
    if (n_in, n_out) != (FEATURE_DIM, n_actions):
        raise ValueError(f"{source} does not fit this environment: it maps {n_in} observations "
                         f"to {n_out} actions, but the cart-pole policy maps the {FEATURE_DIM} "
                         f"features of riskmpc.agents.rl.features.policy_features to "
                         f"{n_actions} force; retrain it with `riskmpc train-rl`")
    if "actor.log_std.weight" not in state:
        raise ValueError(f"{source}: gSDE actors are not supported; train with SB3's default "
                         "(use_sde=False), as `riskmpc train-rl` does")


def build_sac_policy(state: dict[str, Any], action_space: spaces.Box, source: str = "model") -> Any:
    """A ``SACPolicy`` for our feature space and ``action_space``, holding the weights ``state``.

    Raises:
        ValueError: the weights are not a SAC policy, or their input/output sizes do not
            match the features ``(6,)`` and the action space ``(1,)``.
    """
    from stable_baselines3.sac.policies import SACPolicy

    check_sac_state(state, action_space.shape[0], source)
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
    """The SAC actor's forward pass in NumPy (float64), for one state at a time.

    SB3's actor: hidden layers Linear + ReLU (its default, what ``riskmpc train-rl`` and
    :func:`build_sac_policy` use), then the ``mu`` and ``log_std`` heads.

    Args:
        state: SAC policy weights by SB3's names (``actor.latent_pi.{i}.weight/bias``,
            ``actor.mu.*``, ``actor.log_std.*``), arrays or tensors; checked with
            :func:`check_sac_state` and for consistent layer widths.
        source: names the weights in error messages.
    """

    def __init__(self, state: dict[str, Any], n_actions: int = 1, source: str = "model") -> None:
        check_sac_state(state, n_actions, source)

        def layer(prefix: str) -> tuple[np.ndarray, np.ndarray]:
            return (np.asarray(state[f"{prefix}weight"], dtype=np.float64),
                    np.asarray(state[f"{prefix}bias"], dtype=np.float64))

        self.hidden = [layer(k[:-len("weight")]) for k in _layer_keys(state, "actor.latent_pi.")]
        self.mu, self.log_std = layer("actor.mu."), layer("actor.log_std.")
        width = FEATURE_DIM
        for i, (w, b) in enumerate([*self.hidden, self.mu, self.log_std]):
            if w.ndim != 2 or w.shape[1] != width or b.shape != w.shape[:1]:
                raise ValueError(f"{source} has weights that do not fit a SAC actor: a layer "
                                 f"of shape {w.shape} (bias {b.shape}) after width {width}")
            if i < len(self.hidden):
                width = w.shape[0]  # both heads read the last hidden layer
        self.log_std_bounds = LOG_STD_BOUNDS

    def __call__(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(mean, log_std)`` of the pre-tanh Gaussian, each ``(1,)``, for ``features (6,)``."""
        h = np.asarray(features, dtype=np.float64)
        for w, b in self.hidden:
            h = np.maximum(w @ h + b, 0.0)
        log_std = np.clip(self.log_std[0] @ h + self.log_std[1], *self.log_std_bounds)
        return self.mu[0] @ h + self.mu[1], log_std
