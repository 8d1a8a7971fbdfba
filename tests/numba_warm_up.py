"""The test session's numba compiles, shared by its processes: each kernel is compiled
once, by the first process that needs it.

:func:`compile_once` makes numba's ``Dispatcher.compile`` take a lock per kernel and type
signature in a folder the session's processes share. ``tests/conftest.py`` installs it in
the pytest-xdist workers and starts two warm-up processes,
``python -m tests.numba_warm_up DONE LOCKS ORDER``, which run
:func:`riskmpc.evaluation.run.warmup.warm_kernels` under it in two orders (``ORDER``:
``agents-first``, or ``estimators-first``, which starts far from the planner). The first
process to need a kernel compiles it and numba writes it to the session's cache; another
that needs it meanwhile waits until that compile is done, then loads it from the cache. So
a test that calls a kernel the warm-up has not reached yet compiles it on the other core
instead of waiting. A wait cannot deadlock: a process holds the locks of the compiles it
is inside, a chain of callers, and numba's call graph has no cycles.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

from numba.core import dispatcher, sigutils

_compile = dispatcher.Dispatcher.compile


def compile_once(locks: Path, check: Callable[[], None] = lambda: None) -> None:
    """Make numba's ``Dispatcher.compile`` in this process take the kernel's lock in
    ``locks`` (a file made exclusively, holding the holder's pid) before it compiles a
    signature it has not compiled; when another process holds it, wait for that
    process's ``.done`` file, calling ``check`` while waiting, then compile (numba loads
    the kernel from the cache). A wait raises ``RuntimeError`` if the holder ended first."""
    def compile(self, sig):  # type: ignore[no-untyped-def]
        args, _ = sigutils.normalize_signature(sig)
        if tuple(args) in self.overloads:
            return _compile(self, sig)
        fn = self.py_func
        digest = hashlib.sha256(str(args).encode()).hexdigest()[:16]
        lock = locks / f"{fn.__module__}.{fn.__qualname__}-{digest}"
        done = lock.with_name(lock.name + ".done")
        try:
            os.close(os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:  # another process compiles it
            while not done.exists():
                holder = lock.read_text()
                if holder and not Path(f"/proc/{holder}").exists() and not done.exists():
                    raise RuntimeError(f"process {holder} ended while compiling "
                                       f"{fn.__qualname__}") from None
                check()
                time.sleep(0.05)
            return _compile(self, sig)
        lock.write_text(str(os.getpid()))
        try:
            return _compile(self, sig)
        finally:
            done.write_text("")

    dispatcher.Dispatcher.compile = compile


def main(done: str, locks: str, estimators_first: bool = False) -> None:
    """Compile every kernel under :func:`compile_once` and write to ``done`` (JSON,
    atomically) the kernels that no process of the session has compiled when
    :func:`~riskmpc.evaluation.run.warmup.warm_kernels` ends: those it did not reach and
    left no lock (a kernel this process loaded from the cache, compiled by a test, does
    not register its callees here, but they left their locks)."""
    compile_once(Path(locks))
    from riskmpc.evaluation.run.warmup import warm_kernels

    unreached = warm_kernels(estimators_first=estimators_first)
    made = {name.rpartition("-")[0] for name in os.listdir(locks)}
    unreached = [k for k in unreached if k not in made]
    with open(done + ".tmp", "w") as f:
        json.dump(unreached, f)
    os.replace(done + ".tmp", done)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3] == "estimators-first")
