"""The process backend's pool of worker processes.

Each worker is a process with its own pipe to the parent and at most :data:`DEPTH` tasks
sent ahead, so the parent always knows which task a worker was running, and the pool
holds only ``workers x DEPTH`` tasks and no outcome it has handed on: its memory does not
grow with the number of episodes.

Failures, and what the pool does:

- A worker dies (OOM kill, a segfault in compiled code, a plug-in calling ``os._exit``):
  the task it was running runs once more in a fresh worker; if that worker dies too, the
  task becomes an error record ("worker died: signal 9 (SIGKILL)", see
  :func:`~riskmpc.evaluation.run.episode.failed_outcome`) and the run goes on. Tasks that were
  only queued on it are sent elsewhere, not counted as attempts.
- The parent dies (``kill -9``): nothing of the pool outlives it. The fork server and
  the workers ask the kernel for SIGKILL when their parent dies (``PR_SET_PDEATHSIG``,
  Linux, :mod:`~riskmpc.evaluation.run.lifeline`); each worker also closes its copy of the
  fork server's "alive" pipe (so the fork server sees the parent go and exits) and runs a
  watchdog thread on a pipe whose only writer is the parent (every platform). Workers
  ignore Ctrl-C: the parent decides.
- An episode runs past its wall-time limit (``Task.timeout``) and its worker does not
  stop it (stuck in compiled code): at :func:`~riskmpc.evaluation.run.time_limit.kill_after`
  the parent kills the worker and records the task as timed out (not rerun); the tasks
  queued on it are sent elsewhere.
- The parent stops early (Ctrl-C, SIGTERM, an error while storing): :meth:`WorkerPool.close`
  terminates the workers and waits at most a second for each before killing it.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections import deque
from collections.abc import Generator, Iterable, Iterator
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from typing import TYPE_CHECKING, Any

from riskmpc.evaluation.run.episode import Outcome, Task, failed_outcome, run_task
from riskmpc.evaluation.run.lifeline import die_with_parent
from riskmpc.evaluation.run.time_limit import kill_after, timeout_message

if TYPE_CHECKING:
    from multiprocessing.context import ForkServerContext, SpawnContext

#: Tasks sent to a worker before it answers: one running, one waiting in its pipe (the
#: parent stores an outcome while the worker already runs the next task).
DEPTH = 2
#: Attempts of a task whose worker died before it is recorded as failed.
ATTEMPTS = 2
#: Seconds :meth:`WorkerPool.close` waits for a worker to exit before killing it.
GRACE = 1.0


@dataclass
class _Worker:
    process: BaseProcess
    conn: Connection
    sent: deque[Task] = field(default_factory=deque)  # oldest first: the one running
    since: float = 0.0  # time.monotonic() when the running task (sent[0]) started


def describe_exit(exitcode: int | None) -> str:
    """How a worker process ended, for an error record: ``signal 9 (SIGKILL)``,
    ``exit code 3``."""
    if exitcode is None:
        return "unknown exit status"
    if exitcode < 0:
        try:
            return f"signal {-exitcode} ({signal.Signals(-exitcode).name})"
        except ValueError:
            return f"signal {-exitcode}"
    return f"exit code {exitcode}"


class WorkerPool:
    """Up to ``size`` worker processes of ``context`` running tasks (see the module
    docstring)."""

    def __init__(self, context: ForkServerContext | SpawnContext, size: int) -> None:
        self._context = context
        self._size = size
        self._alive_r, self._alive_w = context.Pipe(duplex=False)
        self._workers: list[_Worker] = []
        self._started = 0
        self._todo: Iterator[Task] = iter(())
        self._again: deque[Task] = deque()  # sent before new tasks: requeued or retried
        self._deaths: dict[tuple[str, int, str | None], int] = {}

    def run(self, tasks: Iterable[Task]) -> Iterator[Outcome]:
        """Run ``tasks``; yields each outcome as it arrives (completion order). At most
        ``size x DEPTH`` tasks are taken from ``tasks`` ahead of their outcomes."""
        self._todo = iter(tasks)
        while True:
            self._fill()
            if not any(w.sent for w in self._workers):  # nothing running, nothing left
                return
            ready = set(wait([w.conn for w in self._workers]
                             + [w.process.sentinel for w in self._workers],
                             timeout=self._next_deadline()))
            for worker in self._overdue(ready):
                yield self._kill_overdue(worker)
            for worker in list(self._workers):
                if worker.conn in ready:
                    try:
                        outcome: Outcome | None = worker.conn.recv()
                    except (EOFError, OSError):  # it died (perhaps while answering)
                        outcome = None
                    if outcome is not None:
                        worker.sent.popleft()
                        worker.since = time.monotonic()
                        self._send_more(worker)
                        yield outcome
                        continue
                if worker.conn in ready or worker.process.sentinel in ready:
                    failed = self._bury(worker)
                    if failed is not None:
                        yield failed

    def _take(self) -> Task | None:
        return self._again.popleft() if self._again else next(self._todo, None)

    def _fill(self) -> None:
        """Start workers while tasks are waiting (one task each first, so that a short
        run spreads over all of them), then top every worker up to DEPTH tasks."""
        while len(self._workers) < self._size:
            task = self._take()
            if task is None:
                break
            self._again.appendleft(task)
            self._send_more(self._start(), 1)
        for worker in self._workers:
            self._send_more(worker)

    def _send_more(self, worker: _Worker, depth: int = DEPTH) -> None:
        while len(worker.sent) < depth:
            task = self._take()
            if task is None:
                return
            if not worker.sent:
                worker.since = time.monotonic()
            worker.sent.append(task)
            try:
                worker.conn.send(task)
            except OSError:  # it died meanwhile: _bury sees to what it held
                return

    def _start(self) -> _Worker:
        parent_conn, child_conn = self._context.Pipe(duplex=True)
        self._started += 1
        process = self._context.Process(target=_worker_main, args=(child_conn, self._alive_r),
                                        name=f"riskmpc-worker-{self._started}", daemon=True)
        process.start()
        child_conn.close()
        worker = _Worker(process, parent_conn)
        self._workers.append(worker)
        return worker

    def _deadline(self, worker: _Worker) -> float | None:
        """When the parent kills ``worker`` for its running task's time limit (None: never)."""
        if not worker.sent or worker.sent[0].timeout is None:
            return None
        return worker.since + kill_after(worker.sent[0].timeout)

    def _next_deadline(self) -> float | None:
        """Seconds until the first worker's deadline (None: no limit)."""
        deadlines = [d for d in map(self._deadline, self._workers) if d is not None]
        return max(0.0, min(deadlines) - time.monotonic()) if deadlines else None

    def _overdue(self, ready: set[Any]) -> list[_Worker]:
        """Workers past their deadline that have not answered (nor died)."""
        now = time.monotonic()
        return [w for w in self._workers if w.conn not in ready
                and w.process.sentinel not in ready
                and (deadline := self._deadline(w)) is not None and deadline <= now]

    def _kill_overdue(self, worker: _Worker) -> Outcome:
        """Kill a worker stuck past its task's time limit: the task is recorded as timed
        out, the ones queued on it go elsewhere."""
        self._workers.remove(worker)
        worker.conn.close()
        worker.process.kill()
        _stop(worker.process)
        task = worker.sent.popleft()
        self._again.extendleft(reversed(worker.sent))
        return failed_outcome(task, f"{timeout_message(task.timeout or 0.0)}; it did not stop, so "
                                    "its worker process was killed")

    def _bury(self, worker: _Worker) -> Outcome | None:
        """Remove a dead worker. The task it was running runs again, or, at its last
        attempt, becomes the returned error outcome; tasks only queued on it are sent
        elsewhere (not an attempt)."""
        self._workers.remove(worker)
        worker.conn.close()
        _stop(worker.process)
        if not worker.sent:
            return None
        task = worker.sent.popleft()
        self._again.extendleft(reversed(worker.sent))
        key = (task.agent, task.episode, task.cell)
        self._deaths[key] = self._deaths.get(key, 0) + 1
        if self._deaths[key] < ATTEMPTS:
            self._again.appendleft(task)  # once more, in a fresh worker
            return None
        del self._deaths[key]
        return failed_outcome(task, f"worker died: {describe_exit(worker.process.exitcode)} "
                                    "(also when rerun in a fresh process)")

    def close(self) -> None:
        """Stop every worker: idle ones exit at the closed pipe, busy ones are
        terminated; any still alive after :data:`GRACE` seconds is killed."""
        for worker in self._workers:
            worker.conn.close()
            if worker.sent:
                worker.process.terminate()
        deadline = time.monotonic() + GRACE
        for worker in self._workers:
            _stop(worker.process, max(0.0, deadline - time.monotonic()))
        self._workers.clear()
        self._alive_w.close()
        self._alive_r.close()


def _stop(process: BaseProcess, grace: float = GRACE) -> None:
    """Wait up to ``grace`` seconds for ``process`` to exit, then kill it."""
    process.join(grace)
    if process.exitcode is None:
        process.kill()
        process.join(GRACE)


def run_pool(tasks: Iterable[Task], context: ForkServerContext | SpawnContext,
             size: int) -> Generator[Outcome, None, None]:
    """Run ``tasks`` on a :class:`WorkerPool`; the pool is closed when the iterator is
    exhausted or closed (a caller that stops early should close it)."""
    pool = WorkerPool(context, size)
    try:
        yield from pool.run(tasks)
    finally:
        pool.close()


def _worker_main(conn: Connection, alive: Connection) -> None:
    """A worker: answer each task received on ``conn`` with its outcome, until the
    parent closes the pipe."""
    _tie_to_parent(alive)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    while True:
        try:
            task = conn.recv()
        except EOFError:
            return
        try:
            conn.send(run_task(task))
        except OSError:  # the parent is gone
            return


def _tie_to_parent(alive: Connection) -> None:
    """Make this worker die with the run (see the module docstring)."""
    from multiprocessing import forkserver

    server: Any = forkserver._forkserver  # private: its alive fd, inherited by every child
    if server._forkserver_alive_fd is not None:
        os.close(server._forkserver_alive_fd)
        server._forkserver_alive_fd = None
    # SIGKILL when the fork server (this process's parent) exits, as it does with the
    # run's process: a worker stuck in compiled code cannot run the watchdog
    die_with_parent()
    threading.Thread(target=_watch, args=(alive,), name="riskmpc-watchdog", daemon=True).start()


def _watch(alive: Connection) -> None:
    """Exit this process when the run's process is gone: nothing is ever written to
    ``alive``, so a read returns only at end of file, when its one writer has exited."""
    try:
        alive.recv_bytes()
    except (EOFError, OSError):
        pass
    os._exit(1)
