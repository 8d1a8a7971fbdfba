"""Session set-up: one numba cache for the whole test session, compiled cold once; and the
fixtures several modules share.

``NUMBA_CACHE_DIR`` is set, before any test imports numba, to a fresh folder of this
session (its subprocesses inherit it); under pytest-xdist (``-n 2`` in pyproject's
addopts) every worker of the run uses the same folder, which the pytest process that
started them removes at the end. The cold-versus-warm
reproducibility test runs first: its first ``riskmpc evaluate`` compiles every kernel
into an empty folder of its own, and the test then copies that compilation into the
session's folder, which every later test (and its subprocesses) loads. So the suite
compiles the kernels once, not once per worker and again for that test.

While that compile runs (about a minute on one core) the other worker runs the tests
that need no compiled kernel: the test order is the reproducibility test, then every
module not in :data:`KERNEL_MODULES`, then those. The list only orders the tests (a
module missing from it is correct, at worst it compiles kernels for itself).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

from .helpers import EVALUATE, TINY_RUN

#: Test modules that run numba kernels in the test process (found by refusing every
#: kernel compile in a run without the reproducibility test).
KERNEL_MODULES = frozenset({
    "test_agents_base", "test_predict", "test_estimation_filter", "test_estimation_grid",
    "test_estimation_posterior", "test_estimation_regions", "test_estimation_resampling",
    "test_mpc_agents", "test_mpc_kernels", "test_mpc_lbfgsb", "test_mpc_solver",
    "test_peer_casadi", "test_task_settings"})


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


SESSION_CACHE, _MADE_HERE = _session_cache()
os.environ["NUMBA_CACHE_DIR"] = str(SESSION_CACHE)


def pytest_unconfigure(config: pytest.Config) -> None:
    """The process that made the session's folder removes it (its workers end first)."""
    if _MADE_HERE:
        shutil.rmtree(SESSION_CACHE, ignore_errors=True)


def _module(item: pytest.Item) -> str:
    return item.module.__name__.rpartition(".")[2]


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The reproducibility test first, the modules of :data:`KERNEL_MODULES` last."""
    rank = {"test_reproducibility": 0}
    items.sort(key=lambda i: rank.get(_module(i), 2 if _module(i) in KERNEL_MODULES else 1))


@pytest.fixture()
def run(tmp_path, monkeypatch):
    """A finished 3-episode ``random`` run in ``tmp_path/run`` (the working folder)."""
    from riskmpc.evaluation.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny.toml").write_text(TINY_RUN)
    assert main(EVALUATE + ["tiny.toml", "--out", "run"]) == 0
    return tmp_path / "run"
