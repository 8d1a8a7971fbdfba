"""Where episodes run: ``serial`` (this process), ``process`` (a local pool, the default)
and ``dask`` (a Dask cluster, from the ``cluster`` extra).

Every backend runs :func:`riskmpc.evaluation.episode.run_task` and yields its outcomes in
completion order; the caller writes them, keyed by (agent, episode), so a task that runs
twice (Dask after a worker loss) is harmless. Results do not depend on the backend: seeds
come from the task alone.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed

from riskmpc.evaluation.episode import Outcome, Task, run_task

BACKENDS = ("serial", "process", "dask")
#: One thread per worker: the workers are the parallelism.
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                     "NUMBA_NUM_THREADS")


def default_workers() -> int:
    """Worker processes when ``--workers`` is not given: the number of usable cores."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


def check_backend(backend: str, workers: int | None, scheduler: str | None) -> None:
    """Raise ``ValueError`` (saying what is allowed) for an impossible backend choice."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {list(BACKENDS)}")
    if scheduler is not None and backend != "dask":
        raise ValueError("--scheduler needs --backend dask")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")


def run_tasks(tasks: list[Task], backend: str = "process", *, workers: int | None = None,
              scheduler: str | None = None) -> Iterator[Outcome]:
    """Run ``tasks`` on ``backend``; yields each :class:`Outcome` as it finishes.

    Args:
        workers: processes for ``process`` and for a local Dask cluster (default: cores).
        scheduler: address of a running Dask scheduler (``tcp://host:8786``); only with
            ``dask``. Without it a local cluster of ``workers`` processes is started.
    """
    check_backend(backend, workers, scheduler)
    if not tasks:
        return iter(())
    if backend == "serial":
        return (run_task(t) for t in tasks)
    if backend == "process":
        return _run_process(tasks, workers or default_workers())
    return _run_dask(tasks, workers or default_workers(), scheduler)


def _limit_threads() -> None:
    for name in _THREAD_VARIABLES:
        os.environ.setdefault(name, "1")


def start_fork_server(agents: list[str]) -> None:
    """Start the process backend's fork server now, in the background.

    The workers fork from it, so what it loads once they all inherit: it imports the
    harness and, through :mod:`riskmpc.evaluation.warmup`, the classes of ``agents``
    (their modules cost ~0.7 s to import, otherwise paid by every worker before its first
    episode). Called before the parent's own start-up work (checking the agents, opening
    the store), so the two overlap. A no-op without fork servers (not Linux) or if this
    process already runs one.
    """
    if "forkserver" not in multiprocessing.get_all_start_methods():  # pragma: no cover
        return
    from multiprocessing import forkserver

    from riskmpc.evaluation import warmup

    _limit_threads()  # inherited by the server and the workers
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["riskmpc.evaluation.episode", warmup.__name__])
    os.environ[warmup.VARIABLE] = ",".join(agents)
    try:
        forkserver.ensure_running()  # the server starts with this environment
    finally:
        os.environ.pop(warmup.VARIABLE, None)


def _run_process(tasks: list[Task], workers: int) -> Iterator[Outcome]:
    _limit_threads()  # inherited by the workers, which import numpy afresh
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        # workers fork from a server that has imported the harness once (cheap start);
        # no effect if start_fork_server already started it
        context.set_forkserver_preload(["riskmpc.evaluation.episode"])
    else:  # pragma: no cover - not on Linux
        context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=context)
    try:
        futures = [pool.submit(run_task, t) for t in tasks]
        for future in as_completed(futures):
            yield future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_dask(tasks: list[Task], workers: int, scheduler: str | None) -> Iterator[Outcome]:
    try:
        from dask.distributed import Client, LocalCluster, as_completed as dask_completed
    except ImportError as exc:
        raise ImportError("the dask backend needs the 'cluster' extra: "
                          "pip install 'riskmpc[cluster]'") from exc
    _limit_threads()
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
    client = Client(scheduler if scheduler is not None else cluster)
    try:
        # impure: a retried task must run again, not be deduplicated by Dask's key
        futures = [client.submit(run_task, t, pure=False) for t in tasks]
        for future in dask_completed(futures):
            yield future.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
