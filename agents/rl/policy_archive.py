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
import json
import math
import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any, Literal

import numpy as np
from gymnasium import spaces

from riskmpc.agents.rl.actors import NumpyActor, layer_keys
from riskmpc.agents.rl.features import feature_space
from riskmpc.agents.rl.sb3_import import import_sb3

WEIGHTS_ENTRY = "policy.pth"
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
        if any(n > 1 and s == 0 for n, s in zip(size, stride, strict=False)):
            raise pickle.UnpicklingError("a zero stride on a dimension longer than 1 (a view "
                                         "that repeats its storage)")
        elements = math.prod(size)
        reach = sum((n - 1) * s for n, s in zip(size, stride, strict=False)) + 1
        end = offset + reach if elements else offset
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


def read_policy_settings(path: str | os.PathLike) -> dict[str, Any]:
    """What the forward pass needs from the archive's ``data`` entry, read as JSON (never
    unpickled): ``activation`` (the ``torch.nn`` class name of ``policy_kwargs.
    activation_fn``, None when not set: SB3's default) and ``use_sde``. An archive
    without a readable ``data`` entry gives ``{"activation": None, "use_sde": False}``.

    Raises:
        ValueError: ``data`` is larger than :data:`MAX_WEIGHTS_BYTES`.
    """
    settings: dict[str, Any] = {"activation": None, "use_sde": False}
    try:
        with zipfile.ZipFile(path) as archive:
            if "data" not in archive.namelist():
                return settings
            data = json.loads(_read_entry(archive, "data"))
    except pickle.UnpicklingError as exc:
        raise ValueError(f"refusing {path}: {exc}") from None
    except (zipfile.BadZipFile, OSError, ValueError, RuntimeError):
        return settings
    kwargs = data.get("policy_kwargs") if isinstance(data, dict) else None
    text = kwargs.get("activation_fn") if isinstance(kwargs, dict) else None
    if isinstance(text, str):  # SB3 writes "<class 'torch.nn.modules.activation.ReLU'>"
        match = re.search(r"\.(\w+)'>$", text)
        settings["activation"] = match.group(1) if match else text
    settings["use_sde"] = bool(isinstance(data, dict) and data.get("use_sde") is True)
    return settings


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
    return [int(state[k].shape[0]) for k in layer_keys(state, prefix)]


def check_sac_state(state: dict[str, Any], n_actions: int, source: str = "model") -> None:
    """Raise ``ValueError`` unless ``state`` holds a SAC actor mapping our ``(6,)`` features
    to ``n_actions`` forces (:class:`~riskmpc.agents.rl.actors.NumpyActor`'s checks)."""
    NumpyActor(state, "sac", n_actions, source=source)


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
