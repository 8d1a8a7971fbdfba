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

**One cache per source.** numba checks a cached kernel against its own file only: a kernel
whose callee (in another file) changed is loaded stale from the cache, with the callee's
old code compiled into it. So this module points numba's cache at a folder named by a
hash of every ``.py`` file of riskmpc's kernel code (:func:`source_hash`: the ``riskmpc``
modules, ``riskmpc.envs`` and ``riskmpc.agents``): ``$NUMBA_CACHE_DIR/riskmpc-<hash>``, or
``<user cache>/riskmpc/numba/riskmpc-<hash>`` when ``NUMBA_CACHE_DIR`` is unset (importing
``riskmpc.jit`` sets ``NUMBA_CACHE_DIR`` to that folder). Any edit of that code gives a new
folder, compiled afresh once.

Every kernel :func:`jit` makes is registered in :data:`KERNELS` (of the modules imported so
far), and :func:`uncompiled` names those this process has not compiled or loaded from the
cache yet. :func:`riskmpc.evaluation.run.warmup.warm_kernels` imports every module that
defines kernels and compiles them all (the test session does, once, into its numba cache);
this module, the lowest layer, imports none of them.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numba

F = TypeVar("F", bound=Callable[..., Any])

FLAGS: dict[str, Any] = {"cache": True, "error_model": "numpy", "fastmath": False}
#: the packages besides riskmpc's own modules whose code kernels are compiled from
KERNEL_PACKAGES = ("riskmpc.envs", "riskmpc.agents")


def source_hash(roots: list[Path] | None = None) -> str:
    """sha256 (16 hex digits) over the relative path and content of every ``.py`` file of
    riskmpc's own modules (the first root, not recursed) and of :data:`KERNEL_PACKAGES`
    (found without importing them); ``roots``: other folders, for a test."""
    if roots is None:
        roots = [Path(__file__).resolve().parent]
        for name in KERNEL_PACKAGES:
            spec = importlib.util.find_spec(name)
            roots += [Path(p).resolve() for p in (spec.submodule_search_locations or [])
                      ] if spec else []
    digest = hashlib.sha256()
    for n, root in enumerate(roots):
        files = sorted(root.glob("*.py")) if n == 0 else sorted(root.rglob("*.py"))
        for path in files:
            digest.update(f"{n}/{path.relative_to(root).as_posix()}".encode() + b"\0"
                          + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def _cache_dir() -> str:
    """The folder numba caches riskmpc's kernels in (see the module docstring):
    ``<base>/riskmpc-<hash>``, or ``NUMBA_CACHE_DIR`` itself when it is that folder already
    (a child process of one that set it)."""
    name = f"riskmpc-{source_hash()}"
    base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"),
        "riskmpc", "numba")
    return base if os.path.basename(os.path.normpath(base)) == name else os.path.join(base, name)


# numba re-reads its settings from the environment whenever the environment changes, so the
# folder goes into NUMBA_CACHE_DIR itself (child processes inherit it) and into its config
os.environ["NUMBA_CACHE_DIR"] = _cache_dir()
numba.config.reload_config()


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
