"""The one place that decides how riskmpc's numba kernels are compiled.

Every kernel is compiled with :func:`jit`: ``cache=True`` (compiled once per install, then
loaded from numba's disk cache), ``error_model="numpy"`` (a division by zero gives inf /
NaN as in NumPy instead of raising) and **no fast-math flags**. Fast-math (``contract``,
``reassoc``, ``afn``, ``arcp``, ...) lets LLVM change results by rounding: whether it fuses a
multiply-add or reorders a sum depends on what it can see when it compiles, and a kernel
compiled afresh (its callees inlined into it) and the same kernel loaded from the cache
rounded differently (gradients apart by up to 6e-13; the chaotic closed loop turned that
into episode costs of 8037 against 3383). Strict IEEE arithmetic has one correct result
for every operation, whatever the optimiser does, so the same seed gives the same numbers
bit for bit on a given machine and install, whether the cache is cold or warm, and on
every backend (``tests/test_reproducibility.py``). Across machines the last digits may
still differ (another libm's ``sin``, another CPU); the run records both.

``inline=True`` inlines a small helper into its callers at numba's IR level (speed only:
it cannot change a result under strict arithmetic).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numba

F = TypeVar("F", bound=Callable[..., Any])

FLAGS: dict[str, Any] = {"cache": True, "error_model": "numpy", "fastmath": False}


def jit(fn: F | None = None, *, inline: bool = False) -> Any:
    """``numba.njit`` with the project's :data:`FLAGS`; usable as ``@jit``, ``@jit(inline=True)``
    or ``jit(function)``."""
    options = {**FLAGS, "inline": "always" if inline else "never"}
    if fn is None:
        return numba.njit(**options)
    return numba.njit(**options)(fn)
