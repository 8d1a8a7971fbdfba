"""Session set-up: one numba cache for the whole test session, compiled once, and the
fixtures several modules share.

``NUMBA_CACHE_DIR`` is set, before any test imports numba, to a fresh folder of this
session (its subprocesses inherit it); under pytest-xdist (``-n 2`` in pyproject's
addopts) every worker of the run uses the same folder, which the pytest process that
started them removes at the end.

The kernels are compiled once, by a warm-up process the session starts at once
(:func:`riskmpc.evaluation.run.warmup.warm_kernels`, into that folder), while the tests
that compile nothing run beside it: a test waits for the warm-up (:func:`session_kernels`)
when it first calls a kernel numba has not loaded (the hook on numba's
``Dispatcher.compile`` below), and before it starts if its module runs riskmpc in other
processes (subprocesses, process pools), which would compile on their own; a module
marked ``pytestmark = pytest.mark.in_process`` runs everything in the test's process
and starts at once. A test marked ``own_numba_cache`` (the cold-versus-warm
reproducibility test: its runs compile into an empty folder of their own) never waits.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

#: The environment variable that hands the session's folder from the pytest process
#: that made it to the pytest-xdist workers it starts (they inherit its environment).
_HANDOVER = "RISKMPC_TEST_SESSION_NUMBA_CACHE"


def _session_cache() -> tuple[Path, bool]:
    """``(the session's folder, whether this process made it)``."""
    inherited = os.environ.get(_HANDOVER)
    if inherited is not None:  # an xdist worker: its controller made the folder
        return Path(inherited), False
    path = Path(tempfile.mkdtemp(prefix="riskmpc-numba-cache-"))
    os.environ[_HANDOVER] = str(path)
    return path, True


# numba reads NUMBA_CACHE_DIR when it is imported: riskmpc (which imports it) comes after
assert "numba" not in sys.modules, "numba was imported before the session's cache was set"
SESSION_CACHE, _MADE_HERE = _session_cache()
os.environ["NUMBA_CACHE_DIR"] = str(SESSION_CACHE)

from numba.core import dispatcher as _numba_dispatcher  # noqa: E402
from numba.core import sigutils  # noqa: E402
from numba.core.compiler_lock import global_compiler_lock  # noqa: E402

from .helpers import EVALUATE, TINY_RUN  # noqa: E402  (imports riskmpc, hence numba)

#: what the warm-up process writes when it is done: the kernels it did not reach (JSON)
_DONE = SESSION_CACHE / "warm-kernels.json"
#: its pid (a worker checks that it still runs while it waits)
_PID = SESSION_CACHE / "warm-kernels.pid"
_WARM_UP = """
import json, os, sys
from riskmpc.evaluation.run.warmup import warm_kernels
done = sys.argv[1]
with open(done + ".tmp", "w") as f:
    json.dump(warm_kernels(), f)
os.replace(done + ".tmp", done)
"""


def _start_warm_up() -> subprocess.Popen | None:
    """The warm-up process, started by the process that made the session's folder."""
    if not _MADE_HERE:
        return None
    proc = subprocess.Popen([sys.executable, "-c", _WARM_UP, str(_DONE)],
                            stderr=open(SESSION_CACHE / "warm-kernels.err", "wb"))
    _PID.write_text(str(proc.pid))
    return proc


_WARMING = _start_warm_up()
if not _MADE_HERE:  # a worker: the warm-up (the session's critical path) gets the CPU first
    os.nice(10)


def _check_warm_up() -> None:
    """Stop the session if the warm-up process ended without finishing."""
    pid = int(_PID.read_text())
    try:
        os.kill(pid, 0)
        stat = Path(f"/proc/{pid}/stat")  # ended but not yet reaped by its parent: "Z"
        ended = stat.exists() and stat.read_text().rpartition(")")[2].split()[0] == "Z"
    except (ProcessLookupError, FileNotFoundError):
        ended = True
    if ended:
        if not _DONE.exists():
            err = (SESSION_CACHE / "warm-kernels.err").read_text(errors="replace")
            pytest.exit(f"the numba warm-up process failed: {err[-2000:]}", returncode=3)


def _wait_for_warm_up() -> list[str]:
    """Block until the warm-up process is done; its unreached kernels."""
    while not _DONE.exists():
        _check_warm_up()
        time.sleep(0.1)
    return json.loads(_DONE.read_text())


_compile = _numba_dispatcher.Dispatcher.compile


def _compile_after_the_warm_up(self, sig):  # type: ignore[no-untyped-def]
    """numba's ``Dispatcher.compile``; while the session's warm-up runs, a kernel that is
    not in the cache yet waits for it (then loads from the cache what it compiled)."""
    args, _ = sigutils.normalize_signature(sig)
    while not _DONE.exists():  # until the warm-up has cached this kernel, or is done
        with global_compiler_lock:
            if (tuple(args) in self.overloads
                    or self._cache.load_overload(sig, self.targetctx) is not None):
                break
        _check_warm_up()
        time.sleep(0.2)
    return _compile(self, sig)


_numba_dispatcher.Dispatcher.compile = _compile_after_the_warm_up


def pytest_unconfigure(config: pytest.Config) -> None:
    """The process that made the session's folder removes it (its workers end first),
    the warm-up process ended."""
    if _WARMING is not None and _WARMING.poll() is None:
        _WARMING.kill()
        _WARMING.wait()
    if _MADE_HERE:
        shutil.rmtree(SESSION_CACHE, ignore_errors=True)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The tests with a numba cache of their own first, then those marked ``in_process``
    (they run while the warm-up compiles), then the rest (a stable sort: each group keeps
    its order)."""
    def group(item: pytest.Item) -> int:
        if item.get_closest_marker("own_numba_cache") is not None:
            return 0
        return 1 if item.get_closest_marker("in_process") is not None else 2

    items.sort(key=group)


@pytest.fixture(scope="session")
def session_kernels() -> list[str]:
    """Every kernel of riskmpc compiled into the session's cache, once for the session (by
    the warm-up process; this waits for it). Returns the kernels the warm-up did not reach
    (its :func:`riskmpc.jit.uncompiled`)."""
    return _wait_for_warm_up()


@pytest.fixture(autouse=True)
def compiled_kernels(request: pytest.FixtureRequest) -> None:
    """:func:`session_kernels` before every test that may run riskmpc in another process:
    all but those marked ``own_numba_cache`` or ``in_process``."""
    if (request.node.get_closest_marker("own_numba_cache") is None
            and request.node.get_closest_marker("in_process") is None):
        request.getfixturevalue("session_kernels")


@pytest.fixture()
def run(tmp_path, monkeypatch):
    """A finished 3-episode ``random`` run in ``tmp_path/run`` (the working folder)."""
    from riskmpc.evaluation.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny.toml").write_text(TINY_RUN)
    assert main(EVALUATE + ["tiny.toml", "--out", "run"]) == 0
    return tmp_path / "run"
