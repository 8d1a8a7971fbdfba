"""Session set-up: one numba cache for the whole test session, compiled once, and the
fixtures several modules share.

``NUMBA_CACHE_DIR`` is set, before any test imports numba, to a fresh folder of this
session (its subprocesses inherit it); under pytest-xdist (``-n 2`` in pyproject's
addopts) every worker of the run uses the same folder, which the pytest process that
started them removes at the end.

The autouse fixture :func:`compiled_kernels` compiles every kernel riskmpc's jit module
registers (:func:`riskmpc.evaluation.run.warmup.warm_kernels`) into that folder before a
worker's first test: the first worker to get there compiles, the others wait for it (a
file lock) and then load the kernels from the cache, as every later test and subprocess
does. A test marked ``own_numba_cache`` (the cold-versus-warm reproducibility test: its
runs compile into an empty folder of their own) does not wait for it and runs first, so
that its compile and the session's run side by side.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import sys
import tempfile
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

from .helpers import EVALUATE, TINY_RUN  # noqa: E402  (imports riskmpc, hence numba)


def pytest_unconfigure(config: pytest.Config) -> None:
    """The process that made the session's folder removes it (its workers end first)."""
    if _MADE_HERE:
        shutil.rmtree(SESSION_CACHE, ignore_errors=True)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The tests with a numba cache of their own first (a stable sort: the rest keep their
    order)."""
    items.sort(key=lambda item: item.get_closest_marker("own_numba_cache") is None)


@pytest.fixture(scope="session")
def session_kernels() -> list[str]:
    """Every kernel of riskmpc compiled into the session's cache, once for the session
    (whichever process gets here first; the others wait, then load them from the cache).
    Returns the kernels the warm-up did not reach (the compiling process's
    :func:`riskmpc.jit.uncompiled`)."""
    done = SESSION_CACHE / "warm-kernels.json"
    with open(SESSION_CACHE / "warm-kernels.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not done.exists():
            from riskmpc.evaluation.run.warmup import warm_kernels

            done.write_text(json.dumps(warm_kernels()))
    return json.loads(done.read_text())


@pytest.fixture(autouse=True)
def compiled_kernels(request: pytest.FixtureRequest) -> None:
    """:func:`session_kernels` before every test but those marked ``own_numba_cache``."""
    if request.node.get_closest_marker("own_numba_cache") is None:
        request.getfixturevalue("session_kernels")


@pytest.fixture()
def run(tmp_path, monkeypatch):
    """A finished 3-episode ``random`` run in ``tmp_path/run`` (the working folder)."""
    from riskmpc.evaluation.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny.toml").write_text(TINY_RUN)
    assert main(EVALUATE + ["tiny.toml", "--out", "run"]) == 0
    return tmp_path / "run"
