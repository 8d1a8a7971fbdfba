"""Where episodes run: ``serial`` (this process), ``process`` (a local pool, the default)
and ``dask`` (a Dask cluster, from the ``cluster`` extra).

Every backend runs :func:`riskmpc.evaluation.run.episode.run_task` and yields its outcomes in
completion order; the caller writes them, keyed by (agent, episode), so a task that runs
twice (Dask after a worker loss) is harmless. Results do not depend on the backend: seeds
come from the task alone. Tasks are taken from the caller's iterable a few at a time
(a bounded number in flight), so a long run holds neither all tasks nor all outcomes.

The process backend (:mod:`riskmpc.evaluation.run.workers`) survives a worker that dies and
leaves no process behind when the run's process is killed. The serial backend runs
everything in this process: an agent that kills its process (``os._exit``, a segfault)
ends the run there (the finished episodes are kept).

:func:`parallel_calls` runs other independent work (the parts of a report) on processes
forked from the process backend's server, in order, the same results whatever their number.
"""

from __future__ import annotations

import functools
import logging
import math
import multiprocessing
import os
import re
import signal
from collections.abc import Callable, Generator, Iterable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

from riskmpc.agents.registry import MissingExtraError, install_command
from riskmpc.evaluation.run import lifeline
from riskmpc.evaluation.run.episode import Outcome, Task, failed_outcome, run_task
from riskmpc.evaluation.run.main_guard import check_main_guard
from riskmpc.evaluation.run.workers import DEPTH, run_pool

if TYPE_CHECKING:
    from multiprocessing.context import ForkServerContext, SpawnContext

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
    """Raise ``ValueError`` (saying what is allowed) for an impossible backend choice, and
    (:func:`~riskmpc.evaluation.run.main_guard.check_main_guard`) for a backend other
    than ``serial`` called from a script's top level outside ``if __name__ ==
    "__main__":`` (its worker processes, and the report's, would run the script again)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {list(BACKENDS)}")
    if scheduler is not None and backend != "dask":
        raise ValueError("--scheduler needs --backend dask")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if backend != "serial":
        check_main_guard("the worker processes")


def run_tasks(tasks: Iterable[Task], backend: str = "process", *, workers: int | None = None,
              scheduler: str | None = None, dask: DaskConnection | None = None
              ) -> Generator[Outcome, None, None]:
    """Run ``tasks`` on ``backend``; yields each :class:`Outcome` as it finishes.

    The returned iterator is a generator: a caller that stops before the end (an
    exception, Ctrl-C) should ``close()`` it, which stops the workers at once.

    Args:
        workers: processes for ``process`` and for a local Dask cluster (default: cores).
        scheduler: address of a running Dask scheduler (``tcp://host:8786``); only with
            ``dask``. Without it a local cluster of ``workers`` processes is started.
        dask: a connection made by :func:`connect_dask` (kept open); without it the
            ``dask`` backend connects (and disconnects at the end) itself.
    """
    check_backend(backend, workers, scheduler)
    if backend == "serial":
        return (run_task(t) for t in tasks)
    if backend == "process":
        return run_pool(tasks, fork_context(), workers or default_workers())
    return _run_dask_connected(tasks, dask, scheduler, workers)


def _run_dask_connected(tasks: Iterable[Task], dask: DaskConnection | None,
                        scheduler: str | None, workers: int | None) -> Generator[Outcome, None, None]:
    own = dask is None
    connection = connect_dask(scheduler, workers) if dask is None else dask
    try:
        yield from _run_dask(tasks, connection, workers or default_workers())
    finally:
        if own:
            connection.close()


def _limit_threads() -> None:
    for name in _THREAD_VARIABLES:
        os.environ.setdefault(name, "1")


def start_fork_server(agents: list[str]) -> None:
    """Start the process backend's fork server now, in the background.

    The workers fork from it, so what it loads once they all inherit: it imports the
    harness and, through :mod:`riskmpc.evaluation.run.warmup`, the classes of ``agents``
    (their modules' import, otherwise paid by every worker before its first episode).
    Called before the parent's own start-up work (checking the agents, opening the store),
    so the two overlap. A no-op without fork servers (not Linux) or if this
    process already runs one.
    """
    if "forkserver" not in multiprocessing.get_all_start_methods():  # pragma: no cover
        return
    from riskmpc.evaluation.run import warmup

    os.environ[warmup.VARIABLE] = ",".join(agents)
    try:
        fork_context([warmup.__name__])  # the server starts with this environment
    finally:
        os.environ.pop(warmup.VARIABLE, None)


def fork_context(preload: list[str] | None = None) -> ForkServerContext | SpawnContext:
    """The multiprocessing context of the process backend, its fork server running.

    Workers fork from a server that has imported the harness (and ``preload``) once, for
    a cheap start; if this process runs a server already, it is kept as it is. The
    server and the resource tracker start with Ctrl-C blocked (and then ignore it):
    they stop when this process does (the server through :mod:`~riskmpc.evaluation.
    lifeline`, the tracker when its pipe closes), and a Ctrl-C during their start-up
    makes no traceback of theirs. Without fork servers (not Linux): ``spawn``.
    """
    _limit_threads()  # inherited by the server and the workers
    if "forkserver" not in multiprocessing.get_all_start_methods():  # pragma: no cover
        return multiprocessing.get_context("spawn")
    from multiprocessing import forkserver, resource_tracker

    context = multiprocessing.get_context("forkserver")
    # every episode's metrics use the Fisher information (riskmpc.evaluation.analysis.metrics):
    # imported once here, not in every worker
    context.set_forkserver_preload([lifeline.__name__, "riskmpc.evaluation.run.episode",
                                    "riskmpc.agents.estimation.fisher", *(preload or [])])
    # first the tracker: it blocks SIGINT for its own start, then *unblocks* it
    resource_tracker.ensure_running()
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    os.environ[lifeline.VARIABLE] = str(os.getpid())
    try:
        forkserver.ensure_running()  # the server inherits the mask and the variable
    finally:
        os.environ.pop(lifeline.VARIABLE, None)
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
    return context


def parallel_calls(calls: Sequence[tuple[Any, ...]], workers: int | None = None) -> list[Any]:
    """``[function(*args) for function, *args in calls]``, in order, computed by ``workers``
    processes forked from the process backend's server (default: the cores); in this
    process when one worker (or one call) would do. For the parts of a report that do not
    depend on each other (a sweep's cells, the figures): the results are the same whatever
    ``workers``. Each function must be defined at a module's top level, and the arguments
    and results picklable; the first exception of a call is raised here, and the calls not
    started yet are dropped.
    """
    count = min(workers or default_workers(), len(calls))
    if count <= 1:
        return [_call(c) for c in calls]
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(count, mp_context=fork_context(), initializer=_map_worker)
    try:
        return list(pool.map(_call, calls))
    finally:
        pool.shutdown(cancel_futures=True)


def call_runner(backend: str, workers: int | None) -> Callable[[Sequence[tuple[Any, ...]]], list[Any]]:
    """What a command hands its report as ``run_calls``: :func:`parallel_calls` on
    ``workers`` processes (None: the cores), one process for the ``serial`` backend.

    Raises:
        ValueError: more than one process, asked for from a script's top level outside
            ``if __name__ == "__main__":`` (:func:`~riskmpc.evaluation.run.main_guard.
            check_main_guard`).
    """
    count = 1 if backend == "serial" else workers
    if (count or default_workers()) > 1:
        check_main_guard("the report's worker processes")
    return functools.partial(parallel_calls, workers=count)


def _call(call: tuple[Any, ...]) -> Any:
    function, *args = call
    return function(*args)


def _map_worker() -> None:
    """A :func:`parallel_calls` process: Ctrl-C is the parent's to handle, and it dies
    with the fork server (hence with the run's process)."""
    from riskmpc.evaluation.run.lifeline import die_with_parent

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent()


class DaskConnection:
    """A Dask client connected to its scheduler, and the local cluster behind it (when
    no address was given); :meth:`close` releases both."""

    def __init__(self, client: Any, cluster: Any, address: str) -> None:
        self.client, self.cluster, self.address = client, cluster, address
        # a lost scheduler is reported once, by _run_dask: not also as the client's
        # logged tracebacks
        self._logger = logging.getLogger("distributed.client")
        self._level = self._logger.level
        self._logger.setLevel(logging.CRITICAL)

    def close(self) -> None:
        """Disconnect the client and stop a local cluster."""
        try:
            self.client.close()
            if self.cluster is not None:
                self.cluster.close()
        finally:
            self._logger.setLevel(self._level)


#: A scheduler address: ``tcp://HOST:PORT`` (also tls, ws, wss, ucx) or ``HOST:PORT``.
_ADDRESS = re.compile(r"(?:(?:tcp|tls|ws|wss|ucx)://)?(?:[A-Za-z0-9_.-]+|\[[0-9A-Fa-f:.]+\])"
                      r":\d{1,5}/?")


def connect_dask(scheduler: str | None, workers: int | None, timeout: float = 10.0
                 ) -> DaskConnection:
    """Connect to the Dask scheduler at ``scheduler`` within ``timeout`` seconds, or
    start a local cluster of ``workers`` processes (default: cores) when it is None.

    Raises:
        ValueError: ``scheduler`` is not an address of the form ``tcp://HOST:PORT``.
        ConnectionError: nothing answers there within ``timeout`` (one line, the address).
        MissingExtraError: the ``cluster`` extra is not installed (one line, with the
            install command).
    """
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as exc:
        raise MissingExtraError("--backend dask needs the 'cluster' extra: "
                                f"{install_command('cluster')}") from exc
    if not (isinstance(timeout, (int, float)) and 0 < timeout < math.inf):
        raise ValueError(f"--connect-timeout must be a positive number of seconds, got {timeout!r}")
    _limit_threads()
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers or default_workers(), threads_per_worker=1,
                               processes=True, dashboard_address=None)
        return DaskConnection(Client(cluster), cluster, cluster.scheduler_address)
    if not _ADDRESS.fullmatch(scheduler):
        raise ValueError(f"--scheduler {scheduler!r} is not a Dask scheduler address; give "
                         "tcp://HOST:PORT (e.g. tcp://10.0.0.5:8786)")
    try:
        client = Client(scheduler, timeout=timeout)
    except (OSError, TimeoutError) as exc:  # distributed's own TimeoutError is one
        raise ConnectionError(f"cannot reach the Dask scheduler at {scheduler} within "
                              f"{timeout:g} s ({type(exc).__name__}); check the address and "
                              "that a scheduler runs there (`dask scheduler`), or raise "
                              "--connect-timeout") from None
    return DaskConnection(client, None, scheduler)


def _run_dask(tasks: Iterable[Task], connection: DaskConnection, workers: int
              ) -> Iterator[Outcome]:
    """The tasks on ``connection``'s cluster, a bounded window at a time. A task whose
    workers Dask gave up on (``KilledWorker``) is recorded as failed; losing the
    scheduler raises ``ConnectionError`` naming it."""
    from dask.distributed import as_completed as dask_completed
    from distributed import KilledWorker

    client = connection.client
    todo = iter(tasks)
    tasks_of: dict[Any, Task] = {}

    def submit(task: Task) -> Any:
        # impure: a retried task must run again, not be deduplicated by Dask's key
        future = client.submit(run_task, task, pure=False)
        tasks_of[future.key] = task
        return future

    try:
        in_flight = dask_completed([submit(t) for t in _take(todo, DEPTH * max(workers,
                                                                             _cores(client)))])
        for future in in_flight:
            task = tasks_of.pop(future.key)
            try:
                outcome = future.result()
            except KilledWorker as exc:
                outcome = failed_outcome(task, f"worker died: Dask gave up on the task ({exc})")
            except Exception as exc:  # run_task never raises: the cluster failed
                cause = str(exc).splitlines()[0] if str(exc) else ""
                raise ConnectionError(f"lost the Dask scheduler at {connection.address} "
                                      f"({type(exc).__name__}: {cause})") from exc
            future.release()  # the cluster may forget it now
            for task in _take(todo, 1):
                in_flight.add(submit(task))
            yield outcome
    finally:
        tasks_of.clear()


def _cores(client: Any) -> int:
    """Threads of the cluster behind a Dask ``client``."""
    return sum(client.nthreads().values())


def _take(iterator: Iterator[Task], count: int) -> list[Task]:
    return [task for _, task in zip(range(count), iterator, strict=False)]
