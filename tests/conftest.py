"""Session set-up: one numba cache for the whole test session, compiled once, and the
fixtures several modules share.

``NUMBA_CACHE_DIR`` is set, before any test imports numba, to a fresh folder of this
session (its subprocesses inherit it); under pytest-xdist (``-n 2`` in pyproject's
addopts) every worker of the run uses the same folder, which the pytest process that
started them removes at the end.

The kernels are compiled once, by two warm-up processes the session starts at once
(:func:`riskmpc.evaluation.run.warmup.warm_kernels` in two orders, into that folder, run
by ``tests/numba_warm_up.py``), while the tests run beside them. Every process of the
session compiles under one lock per kernel (:func:`tests.numba_warm_up.compile_once`): a
test that calls a kernel nobody has compiled yet compiles it itself (on the other core),
one that calls a kernel another process is compiling waits for it and loads it from the
cache. A test whose module runs riskmpc in other processes (subprocesses, process pools),
which would compile on their own, waits for the whole warm-up before it starts
(:func:`session_kernels`), or only for the env's kernels if the module is marked
``toy_agents`` (its runs use no agent kernel: :func:`env_kernels`); a module marked
``pytestmark = pytest.mark.in_process`` runs everything in the test's process and starts
at once. A test marked ``own_numba_cache`` (the cold-versus-warm reproducibility test: its
runs compile into an empty folder of their own) never waits.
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

from .helpers import EVALUATE, TINY_RUN  # noqa: E402  (imports riskmpc, hence numba)
from .numba_warm_up import compile_once  # noqa: E402

#: the two warm-up processes: the order each compiles in (``tests/numba_warm_up.py``)
_ORDERS = ("agents-first", "estimators-first")
#: what each writes when it is done: the kernels nobody compiled (JSON)
_DONE = [SESSION_CACHE / f"warm-kernels-{order}.json" for order in _ORDERS]
#: their pids (a worker checks that they still run while it waits)
_PID = SESSION_CACHE / "warm-kernels.pid"
#: the compile locks of the session's processes (``tests/numba_warm_up.py``)
_LOCKS = SESSION_CACHE / "compile-locks"
_LOCKS.mkdir(exist_ok=True)


def _start_warm_up() -> list[subprocess.Popen]:
    """The warm-up processes, started by the process that made the session's folder."""
    if not _MADE_HERE:
        return []
    procs = [subprocess.Popen([sys.executable, "-m", "tests.numba_warm_up", str(done),
                               str(_LOCKS), order], cwd=Path(__file__).resolve().parents[1],
                              stderr=open(done.with_suffix(".err"), "wb"))
             for order, done in zip(_ORDERS, _DONE, strict=True)]
    _PID.write_text(" ".join(str(p.pid) for p in procs))
    return procs


_WARMING = _start_warm_up()


def pytest_collection_finish(session: pytest.Session) -> None:
    """A worker, done collecting, yields the CPU to the warm-up (the session's critical
    path): nice 10 from here (collecting first at the same priority: a worker that
    collects late starts every test late)."""
    if not _MADE_HERE:
        os.nice(10)


def _check_warm_up() -> None:
    """Stop the session if a warm-up process ended without finishing."""
    for pid, done in zip(map(int, _PID.read_text().split()), _DONE, strict=True):
        try:
            os.kill(pid, 0)
            stat = Path(f"/proc/{pid}/stat")  # ended but not yet reaped by its parent: "Z"
            ended = stat.exists() and stat.read_text().rpartition(")")[2].split()[0] == "Z"
        except (ProcessLookupError, FileNotFoundError):
            ended = True
        if ended and not done.exists():
            err = done.with_suffix(".err").read_text(errors="replace")
            pytest.exit(f"a numba warm-up process failed: {err[-2000:]}", returncode=3)


def _wait_for_warm_up() -> list[str]:
    """Block until the warm-up processes are done; the kernels none of them reached."""
    while not all(done.exists() for done in _DONE):
        _check_warm_up()
        time.sleep(0.1)
    unreached = [set(json.loads(done.read_text())) for done in _DONE]
    return sorted(set.intersection(*unreached))


compile_once(_LOCKS, _check_warm_up)


def pytest_unconfigure(config: pytest.Config) -> None:
    """The process that made the session's folder removes it (its workers end first),
    the warm-up process ended."""
    for proc in _WARMING:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if _MADE_HERE:
        shutil.rmtree(SESSION_CACHE, ignore_errors=True)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The tests with a numba cache of their own first, then those marked ``toy_agents``
    (they need only the env's kernels, which the warm-up compiles first), then those
    marked ``in_process`` (they run while the warm-up compiles the rest), then the others
    (a stable sort: each group keeps its order)."""
    def group(item: pytest.Item) -> int:
        for rank, marker in enumerate(("own_numba_cache", "toy_agents", "in_process")):
            if item.get_closest_marker(marker) is not None:
                return rank
        return 3

    items.sort(key=group)


@pytest.fixture(scope="session")
def session_kernels() -> list[str]:
    """Every kernel of riskmpc compiled into the session's cache, once for the session (by
    the warm-up process; this waits for it). Returns the kernels the warm-up did not reach
    (its :func:`riskmpc.jit.uncompiled`)."""
    return _wait_for_warm_up()


@pytest.fixture(scope="session")
def env_kernels() -> None:
    """The kernels of the registered environment's step in the session's cache: this
    process steps it once (compiling them under the session's locks, or loading them)."""
    import gymnasium as gym

    import riskmpc.envs  # noqa: F401  (registers the environment)

    env = gym.make("riskmpc/HiddenCartPole-v0")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    env.close()


@pytest.fixture(autouse=True)
def compiled_kernels(request: pytest.FixtureRequest) -> None:
    """Before every test that may run riskmpc in another process (all but those marked
    ``own_numba_cache`` or ``in_process``): :func:`env_kernels` for a module marked
    ``toy_agents`` (its runs use only agents that call no kernel of riskmpc's agents:
    ``random`` and the tests' own), else :func:`session_kernels`. A kernel a process
    then lacks is compiled by that process, beside the warm-up: slower, never wrong."""
    node = request.node
    if node.get_closest_marker("own_numba_cache") or node.get_closest_marker("in_process"):
        return
    request.getfixturevalue("env_kernels" if node.get_closest_marker("toy_agents")
                            else "session_kernels")


@pytest.fixture()
def run(tmp_path, monkeypatch):
    """A finished 3-episode ``random`` run in ``tmp_path/run`` (the working folder)."""
    from riskmpc.evaluation.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny.toml").write_text(TINY_RUN)
    assert main(EVALUATE + ["tiny.toml", "--out", "run"]) == 0
    return tmp_path / "run"
