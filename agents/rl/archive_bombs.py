"""Hostile SB3 archives for :func:`riskmpc.agents.rl.policy_archive.read_policy_arrays`, and
the peak memory of reading each in a fresh process.

Each is built small on disk (at most ~1 MB for ``size`` = 1 GiB) without torch: the
``policy.pth`` inside is a ``torch.save`` zip whose ``data.pkl`` is written with stand-ins
for torch's tensor rebuild function and storage type. Used by ``tests/test_archive_bombs.py``
(small sizes; the slow test at 1 GiB with :func:`read_archives`) and
``benchmarks/stress_inputs.py`` / ``stress_processes.py --archives`` (the same, printed).
"""

from __future__ import annotations

import collections
import io
import pickle
import subprocess
import sys
import types
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from riskmpc.agents.rl.agent import shipped_policy_path

#: name -> what the archive does
KINDS = {"inflate": "policy.pth deflates to `size` bytes of zeros (a zip bomb)",
         "storage": "a tensor storage entry of `size` bytes inside policy.pth",
         "stride": "a 1-element storage viewed as (16384, 16384) with stride 0",
         "count": "a storage declaring `size` / 4 floats in a 4-byte entry",
         "encrypted": "policy.pth flagged as encrypted",
         "truncated": "policy.pth's compressed stream ends halfway (a cut download)"}
_CHUNK = 2**22
#: [MB] the peak RSS a refusal must stay under (:func:`read_archives`)
PEAK_LIMIT_MB = 200.0


class _StorageRef:
    def __init__(self, key: str, count: int) -> None:
        self.key, self.count = key, count


def _fake_torch() -> tuple[types.ModuleType, types.ModuleType]:
    torch, utils = types.ModuleType("torch"), types.ModuleType("torch._utils")

    def _rebuild_tensor_v2(*args: Any) -> Any:  # pragma: no cover - only pickled, never called
        raise AssertionError

    class FloatStorage:
        pass

    _rebuild_tensor_v2.__module__, _rebuild_tensor_v2.__qualname__ = ("torch._utils",
                                                                       "_rebuild_tensor_v2")
    FloatStorage.__module__, FloatStorage.__qualname__ = "torch", "FloatStorage"
    vars(utils).update(_rebuild_tensor_v2=_rebuild_tensor_v2)
    vars(torch).update(FloatStorage=FloatStorage, _utils=utils)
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
    count = 1
    shape: tuple[int, ...] = (1,)
    stride: tuple[int, ...] = (1,)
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


#: what :func:`read_archives` runs in a fresh process: the reader's message, then its peak
#: RSS [kB] (its own ``VmHWM``, which starts anew at exec; ``ru_maxrss`` would also count
#: the RSS of the parent it was forked from: a 500 MB test session made every refusal look
#: like 500 MB)
_READ = ("import resource, sys\n"
         "from riskmpc.agents.rl.policy_archive import read_policy_arrays\n"
         "try:\n    read_policy_arrays(sys.argv[1]); print('ACCEPTED')\n"
         "except ValueError as exc:\n    print(str(exc)[:160])\n"
         "try:\n"
         "    peak = next(int(line.split()[1]) for line in open('/proc/self/status')\n"
         "                if line.startswith('VmHWM:'))\n"
         "except (OSError, StopIteration):\n"
         "    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
         "print(peak / 1024)\n")


@dataclass(frozen=True)
class Reading:
    """One archive read in a fresh process."""

    kind: str  #: ``"shipped"`` or one of :data:`KINDS`
    path: Path
    message: str  #: ``"ACCEPTED"``, or the start of the ValueError's message
    peak_mb: float  #: the process's peak RSS [MB] (NaN: not reported)
    returncode: int

    @property
    def failed(self) -> bool:
        """Over :data:`PEAK_LIMIT_MB`, a hostile archive accepted or the shipped one refused,
        or the process failed."""
        refused = self.message != "ACCEPTED"
        return (not self.peak_mb < PEAK_LIMIT_MB or refused != (self.kind != "shipped")
                or self.returncode != 0)


def read_archives(folder: Path, size: int = 2**30) -> list[Reading]:
    """The shipped policy and each archive of :data:`KINDS` (built into ``folder`` at
    ``size``), each read in a fresh process."""
    readings = []
    for kind in ("shipped", *KINDS):
        path = shipped_policy_path() if kind == "shipped" else build(kind, folder, size)
        res = subprocess.run([sys.executable, "-c", _READ, str(path)], capture_output=True,
                             text=True, timeout=300, check=False)
        message, peak = (res.stdout.strip().splitlines() + ["?", "nan"])[:2]
        readings.append(Reading(kind, path, message, float(peak), res.returncode))
    return readings
