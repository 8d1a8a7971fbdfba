"""Processes of a run that must not outlive its process: the fork server and workers.

:func:`die_with_parent` asks the Linux kernel to SIGKILL this process when its parent
exits (``PR_SET_PDEATHSIG``), which works even while the process is busy in compiled code
or importing. The process backend's fork server calls it at its start, as the first
module it preloads (this one, with :data:`VARIABLE` set to the run's pid), so a killed
run takes the server with it even during the server's seconds of preloading; each
worker calls it too (its parent is the fork server). Elsewhere than on Linux it does
nothing, and the workers' watchdog thread (:mod:`riskmpc.evaluation.run.workers`) remains.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

VARIABLE = "RISKMPC_LIFELINE_PARENT"
_PR_SET_PDEATHSIG = 1


def die_with_parent(parent: int | None = None) -> None:
    """SIGKILL this process when its parent exits (Linux). With ``parent``, the pid its
    parent must have: if the parent died before this call, exit now."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if parent is not None and os.getppid() != parent:
        os._exit(1)


if VARIABLE in os.environ:  # imported by the fork server as its first preload module
    die_with_parent(int(os.environ.pop(VARIABLE)))
