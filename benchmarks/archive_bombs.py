"""Hostile SB3 archives for :func:`riskmpc.agents.rl.policy_archive.read_policy_arrays`.

Each is built small on disk (at most ~1 MB for ``size`` = 1 GiB) without torch: the
``policy.pth`` inside is a ``torch.save`` zip whose ``data.pkl`` is written with stand-ins
for torch's tensor rebuild function and storage type. Used by ``tests/test_rl.py`` (small
sizes) and ``benchmarks/stress_processes.py --archives`` (the issue's sizes, with the peak
RSS of each refusal).
"""

from __future__ import annotations

import collections
import io
import pickle
import sys
import types
import zipfile
from pathlib import Path

#: name -> what the archive does
KINDS = {"inflate": "policy.pth deflates to `size` bytes of zeros (a zip bomb)",
         "storage": "a tensor storage entry of `size` bytes inside policy.pth",
         "stride": "a 1-element storage viewed as (16384, 16384) with stride 0",
         "count": "a storage declaring `size` / 4 floats in a 4-byte entry",
         "encrypted": "policy.pth flagged as encrypted",
         "truncated": "policy.pth's compressed stream ends halfway (a cut download)"}
_CHUNK = 2**22


class _StorageRef:
    def __init__(self, key: str, count: int) -> None:
        self.key, self.count = key, count


def _fake_torch() -> tuple[types.ModuleType, types.ModuleType]:
    torch, utils = types.ModuleType("torch"), types.ModuleType("torch._utils")

    def _rebuild_tensor_v2(*args):  # pragma: no cover - only pickled, never called
        raise AssertionError

    class FloatStorage:
        pass

    _rebuild_tensor_v2.__module__, _rebuild_tensor_v2.__qualname__ = ("torch._utils",
                                                                       "_rebuild_tensor_v2")
    FloatStorage.__module__, FloatStorage.__qualname__ = "torch", "FloatStorage"
    utils._rebuild_tensor_v2, torch.FloatStorage, torch._utils = (_rebuild_tensor_v2,
                                                                  FloatStorage, utils)
    return torch, utils


def _data_pkl(storage_count: int, size: tuple[int, ...], stride: tuple[int, ...]) -> bytes:
    """``data.pkl`` of ``{"w": tensor}`` on storage ``"0"`` (``storage_count`` floats)."""
    torch, utils = _fake_torch()
    saved = {k: sys.modules.get(k) for k in ("torch", "torch._utils")}
    sys.modules.update({"torch": torch, "torch._utils": utils})
    try:
        class Tensor:
            def __reduce__(self):
                return (utils._rebuild_tensor_v2, (_StorageRef("0", storage_count), 0, size,
                                                   stride, False, collections.OrderedDict()))

        class Pickler(pickle.Pickler):
            def persistent_id(self, obj):
                if isinstance(obj, _StorageRef):
                    return ("storage", torch.FloatStorage, obj.key, "cpu", obj.count)
                return None

        buffer = io.BytesIO()
        Pickler(buffer, protocol=2).dump(collections.OrderedDict(w=Tensor()))
        return buffer.getvalue()
    finally:
        for key, module in saved.items():
            if module is None:
                sys.modules.pop(key, None)
            else:
                sys.modules[key] = module


def _zeros_entry(archive: zipfile.ZipFile, name: str, size: int) -> None:
    info = zipfile.ZipInfo(name)
    info.compress_type = zipfile.ZIP_DEFLATED
    with archive.open(info, "w", force_zip64=True) as fh:
        for start in range(0, size, _CHUNK):
            fh.write(bytes(min(_CHUNK, size - start)))


def _policy_pth(kind: str, size: int) -> bytes:
    buffer = io.BytesIO()
    count, shape, stride = 1, (1,), (1,)
    if kind == "stride":
        shape, stride = (16384, 16384), (0, 0)
    elif kind in ("count", "storage"):
        count, shape = size // 4, (size // 4,)
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as weights:
        weights.writestr("archive/data.pkl", _data_pkl(count, shape, stride))
        weights.writestr("archive/byteorder", "little")
        if kind == "storage":
            _zeros_entry(weights, "archive/data/0", size)
        else:
            weights.writestr("archive/data/0", bytes(4))
    return buffer.getvalue()


def build(kind: str, folder: Path, size: int = 2**30) -> Path:
    """Write the archive ``kind`` (one of :data:`KINDS`) into ``folder``; returns its path."""
    path = Path(folder) / f"bomb-{kind}.zip"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("data", "{}")
        if kind == "inflate":
            _zeros_entry(archive, "policy.pth", size)
        elif kind in ("encrypted", "truncated"):
            archive.writestr("policy.pth", _policy_pth("stride", size))
        else:
            archive.writestr("policy.pth", _policy_pth(kind, size))
    if kind in ("encrypted", "truncated"):
        _patch_central_entry(path, "policy.pth", kind)
    return path


def _patch_central_entry(path: Path, name: str, kind: str) -> None:
    """Flag entry ``name`` as encrypted, or halve its compressed size (the stream then
    ends early), in the central directory of the zip ``path``."""
    data = bytearray(path.read_bytes())
    at = data.rfind(b"PK\x01\x02")
    while at >= 0 and data[at + 46:at + 46 + len(name)] != name.encode():
        at = data.rfind(b"PK\x01\x02", 0, at)
    if kind == "encrypted":
        data[at + 8] |= 0x1
    else:
        size = int.from_bytes(data[at + 20:at + 24], "little")
        data[at + 20:at + 24] = (size // 2).to_bytes(4, "little")
    path.write_bytes(bytes(data))
