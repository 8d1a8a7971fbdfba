"""Preloading of the process backend's fork server (see
:func:`riskmpc.evaluation.backends.start_fork_server`).

The fork server imports this module at its start. If :data:`VARIABLE` is set, it names
the agents of the run (comma-separated); their classes are loaded here (importing their
modules once, not in every worker), and every worker forked afterwards inherits them.
An agent that fails to load is skipped: it fails in its own episodes, with its error
recorded. Nothing of an episode runs here (an agent's first ``act`` still loads its
compiled kernels, in the worker).
"""

from __future__ import annotations

import os

from riskmpc.evaluation.agent_builder import agent_class

VARIABLE = "RISKMPC_PRELOAD_AGENTS"


def preload(names: list[str]) -> None:
    """Load the agent classes ``names``, ignoring every failure."""
    for name in names:
        try:
            agent_class(name)  # cached for the episodes of every worker forked later
        except BaseException:  # even SystemExit or KeyboardInterrupt: the server must live
            pass


if VARIABLE in os.environ:  # imported by the fork server as a preload module
    preload([n for n in os.environ.pop(VARIABLE).split(",") if n])
