"""The per-episode wall-time limit (``--episode-timeout``): a function called with a
deadline, on whatever thread the backend runs it.

- On a process's main thread (the serial backend, a process-backend worker) an interval
  timer (``SIGALRM``) raises :class:`EpisodeTimeout` inside the running code when the time
  is up: a ``time.sleep``, a spinning Python loop and the solver's Python steps are all
  interrupted. Code that stays in compiled code without returning to the interpreter is
  not; the process backend's parent kills such a worker a little later
  (:func:`kill_after`, :mod:`riskmpc.evaluation.run.workers`).
- On another thread (a Dask worker runs tasks in a thread pool) the function runs in a
  daemon thread of its own; when the time is up the caller gets :class:`EpisodeTimeout` at
  once and the stuck thread is asked to stop (an asynchronous exception, delivered at its
  next Python instruction), so the worker goes on with its next task.

:class:`EpisodeTimeout` is a ``BaseException``: an agent's ``except Exception`` does not
swallow it.
"""

from __future__ import annotations

import ctypes
import math
import signal
import threading
from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")
#: The default of ``--episode-timeout`` [s].
DEFAULT_TIMEOUT = 600.0


class EpisodeTimeout(BaseException):
    """An episode ran longer than its wall-time limit; the message is the record's error."""


def timeout_message(seconds: float) -> str:
    """The error of an episode over its limit: ``timed out after 600 s``."""
    return f"timed out after {seconds:g} s (--episode-timeout)"


def check_timeout(seconds: Any) -> float | None:
    """``seconds`` as a float if it is a positive finite number (None: no limit); else
    ``ValueError`` naming the option."""
    if seconds is None:
        return None
    if (isinstance(seconds, bool) or not isinstance(seconds, (int, float))
            or not 0 < seconds < math.inf):
        raise ValueError(f"--episode-timeout must be a positive number of seconds, got "
                         f"{seconds!r}")
    return float(seconds)


def kill_after(seconds: float) -> float:
    """Seconds after which the process backend kills a worker whose episode has not
    answered its limit of ``seconds`` (stuck in compiled code): 10 % more, at least 1 s."""
    return seconds + max(1.0, 0.1 * seconds)


def call_with_limit(fn: Callable[[], T], seconds: float | None) -> T:
    """``fn()``, or :class:`EpisodeTimeout` once it has run ``seconds`` (None: no limit)."""
    if seconds is None:
        return fn()
    if threading.current_thread() is threading.main_thread():
        return _with_alarm(fn, seconds)
    return _in_thread(fn, seconds)


def _with_alarm(fn: Callable[[], T], seconds: float) -> T:
    def expire(signum: int, frame: Any) -> None:
        raise EpisodeTimeout(timeout_message(seconds))

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        return fn()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _in_thread(fn: Callable[[], T], seconds: float) -> T:
    result: dict[str, Any] = {}

    def target() -> None:
        try:
            result["value"] = fn()
        except BaseException as exc:  # handed to the caller
            result["error"] = exc

    thread = threading.Thread(target=target, name="riskmpc-episode", daemon=True)
    thread.start()
    thread.join(seconds)
    if thread.is_alive():
        if thread.ident is not None:  # stop it at its next Python instruction
            ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread.ident),
                                                       ctypes.py_object(EpisodeTimeout))
        raise EpisodeTimeout(timeout_message(seconds))
    if "error" in result:
        raise result["error"]
    return result["value"]
