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

Every kernel :func:`jit` makes is registered in :data:`KERNELS` (of the modules imported so
far), and :func:`uncompiled` names those this process has not compiled or loaded from the
cache yet. :func:`riskmpc.evaluation.run.warmup.warm_kernels` imports every module that
defines kernels and compiles them all (the test session does, once, into its numba cache);
this module, the lowest layer, imports none of them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numba

F = TypeVar("F", bound=Callable[..., Any])

FLAGS: dict[str, Any] = {"cache": True, "error_model": "numpy", "fastmath": False}


@dataclass(frozen=True)
class Kernel:
    """A kernel :func:`jit` made: its numba dispatcher, and whether it is inlined (an inlined
    helper is compiled into its callers, never on its own)."""

    dispatcher: Any
    inline: bool

    @property
    def name(self) -> str:
        """``module.function``."""
        fn = self.dispatcher.py_func
        return f"{fn.__module__}.{fn.__qualname__}"


#: Every kernel made by :func:`jit` in this process, in the order made.
KERNELS: list[Kernel] = []


def jit(fn: F | None = None, *, inline: bool = False) -> Any:
    """``numba.njit`` with the project's :data:`FLAGS`; usable as ``@jit``, ``@jit(inline=True)``
    or ``jit(function)``. The kernel is registered in :data:`KERNELS`."""
    options = {**FLAGS, "inline": "always" if inline else "never"}

    def make(function: F) -> Any:
        dispatcher = numba.njit(**options)(function)
        KERNELS.append(Kernel(dispatcher, inline))
        return dispatcher

    return make if fn is None else make(fn)


def uncompiled() -> list[str]:
    """The names of the registered kernels, inlined helpers left out, with no compiled (or
    loaded from the cache) version in this process."""
    return [k.name for k in KERNELS if not k.inline and not k.dispatcher.signatures]
