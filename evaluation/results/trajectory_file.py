"""Reading a trajectory ``.npz`` file, checked before it takes memory.

A file in a results folder may be damaged or hostile (an archive that inflates to
gigabytes, an array header declaring a billion rows). :func:`read_trajectory` reads the
zip directory first, and each array's ``.npy`` header before its data, and refuses the
file, with one line naming it, unless every member is an array of
:class:`~riskmpc.evaluation.results.trajectory.Trajectory` (no other member), plain
float64 in C order, of the shape that field has for an episode of ``T <= max_steps``
steps, and its declared size in the archive is exactly that array's (so what is inflated
is bounded by the shapes: ``zipfile`` never inflates a member past its declared size, and
a stream longer than that fails its CRC check).
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import fields
from pathlib import Path
from typing import IO, Any

import numpy as np

from riskmpc.evaluation.results.trajectory import VECTOR_DIAGNOSTICS, Trajectory

_FIELDS = {f.name for f in fields(Trajectory)}
#: Fields of two columns per step; ``states`` has T+1 rows of 4; the rest below are fixed.
_PAIRS = {*VECTOR_DIAGNOSTICS, "theta_path"}
_FIXED: dict[str, tuple[int, ...]] = {"theta_true": (2,), "theta_final": (2,), "covered": ()}
_METHODS = (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED)
_FLOAT = np.dtype("<f8")


class TrajectoryFileError(ValueError):
    """A trajectory file is not one the store writes; the message names the file."""


def expected_shape(name: str, steps: int) -> tuple[int, ...]:
    """The shape of field ``name`` for an episode of ``steps`` steps."""
    if name in _FIXED:
        return _FIXED[name]
    if name == "states":
        return (steps + 1, 4)
    return (steps, 2) if name in _PAIRS else (steps,)


def _header(fh: IO[bytes]) -> tuple[tuple[int, ...], bool, np.dtype[Any], int]:
    """``(shape, fortran_order, dtype, header bytes)`` of the ``.npy`` stream ``fh``."""
    fmt = np.lib.format
    version = fmt.read_magic(fh)
    if version == (1, 0):
        shape, fortran, dtype = fmt.read_array_header_1_0(fh, max_header_size=10_000)
    elif version in ((2, 0), (3, 0)):
        shape, fortran, dtype = fmt.read_array_header_2_0(fh, max_header_size=10_000)
    else:
        raise ValueError(f"unknown .npy version {version}")
    return shape, fortran, dtype, fh.tell()


def read_trajectory(path: Path, max_steps: int) -> Trajectory:
    """The trajectory in ``path``, or :class:`TrajectoryFileError` naming the file if it is
    not one an episode of at most ``max_steps`` steps gives (see the module docstring) or
    its bytes do not read (a failed CRC). The zip directory is checked first, then each
    member's ``.npy`` header before its data are read into an array of the checked shape."""
    try:
        with zipfile.ZipFile(path) as archive:
            members = {i.filename: i for i in archive.infolist()}
            names = {m[:-4] for m in members if m.endswith(".npy")}
            stray = sorted(m for m in members if not m.endswith(".npy") or m[:-4] not in _FIELDS)
            if stray:
                raise ValueError(f"members that are no trajectory array: {stray[:5]}")
            if "actions" not in names:
                raise ValueError("no actions.npy")
            for info in members.values():
                if info.flag_bits & 0x1:
                    raise ValueError(f"{info.filename} is encrypted")
                if info.compress_type not in _METHODS:
                    raise ValueError(f"{info.filename}: compression {info.compress_type} is "
                                     "not supported")
                if info.file_size > 128 + 8 * 4 * (max_steps + 1) + 10_000:
                    raise ValueError(f"{info.filename} declares {info.file_size} bytes, more "
                                     f"than an episode of {max_steps} steps has")
            steps: int | None = None
            arrays: dict[str, np.ndarray] = {}
            for name in ["actions", *sorted(names - {"actions"})]:
                info = members[f"{name}.npy"]
                with archive.open(info) as fh:
                    shape, fortran, dtype, header = _header(fh)
                    if steps is None:
                        steps = shape[0] if len(shape) == 1 else -1
                        if not 0 <= steps <= max_steps:
                            raise ValueError(f"actions.npy has shape {shape}, not (T,) with T <= "
                                             f"max_steps {max_steps}")
                    want = expected_shape(name, steps)
                    if dtype != _FLOAT or fortran or tuple(shape) != want:
                        raise ValueError(f"{info.filename} is {dtype} {tuple(shape)}"
                                         f"{' (Fortran order)' if fortran else ''}, not float64 "
                                         f"{want}")
                    if info.file_size != header + 8 * math.prod(want):
                        raise ValueError(f"{info.filename} declares {info.file_size} bytes, not "
                                         f"the {header + 8 * math.prod(want)} its header gives")
                    arrays[name] = _read_data(fh, want, info.filename)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, RuntimeError,
            NotImplementedError) as exc:
        cause = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise TrajectoryFileError(f"{path}: {type(exc).__name__}: {cause}") from None
    return Trajectory.from_arrays(arrays)


def _read_data(fh: IO[bytes], shape: tuple[int, ...], member: str) -> np.ndarray:
    """The float64 array ``shape`` that follows the header in ``fh``, read to the member's
    end (where ``zipfile`` checks its CRC)."""
    out = np.empty(shape, dtype=_FLOAT)
    view = out.data.cast("B")
    done = 0
    while done < len(view):
        n = fh.readinto(view[done:])  # type: ignore[attr-defined]
        if not n:
            raise ValueError(f"{member} ends before its {len(view)} bytes of data")
        done += n
    if fh.read(1):
        raise ValueError(f"{member} holds more than its header gives")
    return out
