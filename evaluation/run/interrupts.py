"""SIGINT and SIGTERM on the command line: either stops a run cleanly, once.

:func:`handling_signals` makes both raise :class:`Interrupted`, a ``KeyboardInterrupt``,
so SIGTERM (what ``timeout``, Slurm, systemd and ``docker stop`` send) runs the same
clean-up as Ctrl-C: the workers are stopped, the finished episodes stay, and the exit
code is 128 + the signal number (130, 143). The first signal makes the process ignore
both from then on (a handler that does nothing, :func:`_ignore`), to its exit, so a
second Ctrl-C or a SIGTERM can break neither the clean-up, which is bounded
(:data:`riskmpc.evaluation.run.workers.GRACE`), nor the exit.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived; :attr:`signum` says which."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def exit_code(exc: KeyboardInterrupt) -> int:
    """The shell's code for a process stopped by the signal behind ``exc`` (130 for
    SIGINT, also for a plain ``KeyboardInterrupt``; 143 for SIGTERM)."""
    return 128 + getattr(exc, "signum", signal.SIGINT)


def interrupt_behind(exc: BaseException) -> KeyboardInterrupt | None:
    """The ``KeyboardInterrupt`` that ``exc`` is, or that it was raised while handling (its
    ``__context__`` chain): a signal that came inside a ``with`` block whose clean-up then
    failed (a ZIP archive closed while a member was being written raises ``ValueError``)
    is still the signal. None if there is none."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        if isinstance(current, KeyboardInterrupt):
            return current
        seen.add(id(current))
        current = current.__context__
    return None


def signal_name(exc: KeyboardInterrupt) -> str:
    """``SIGINT`` or ``SIGTERM``."""
    return signal.Signals(getattr(exc, "signum", signal.SIGINT)).name


@contextmanager
def handling_signals() -> Iterator[None]:
    """Within the block, SIGINT and SIGTERM raise :class:`Interrupted` (see the module
    docstring). At its end the previous handlers are restored, unless a signal came:
    then both are ``SIG_IGN`` from there on (the process is on its way out)."""
    previous = {sig: signal.signal(sig, _interrupt) for sig in SIGNALS}
    try:
        yield
    finally:
        if signal.getsignal(signal.SIGINT) is _interrupt:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        elif signal.getsignal(signal.SIGINT) is _ignore:  # a signal came: SIG_IGN to the
            for sig in SIGNALS:  # exit (Python's finalization resets a Python handler to
                signal.signal(sig, signal.SIG_IGN)  # SIG_DFL: a late signal would kill);
                # signal.signal first runs the handlers of signals caught but not yet run


def _interrupt(signum: int, frame: FrameType | None) -> None:
    for sig in SIGNALS:
        signal.signal(sig, _ignore)  # one clean-up, not interrupted again
    raise Interrupted(signum)


def _ignore(signum: int, frame: FrameType | None) -> None:
    """Every signal after the first, within the block. Not yet ``SIG_IGN``: a second signal
    that came with the first (a SIGTERM a millisecond after Ctrl-C) is already caught by
    Python's C handler, and its Python handler runs after the first one's; finding
    ``SIG_IGN`` there, Python prints ``OSError: Signal 15 ignored due to race condition``
    with a traceback. :func:`handling_signals` sets ``SIG_IGN`` at its end."""
