"""Messages of the ``riskmpc`` command line: the ``riskmpc`` logger and the progress display.

Status and warnings go to the logger ``riskmpc`` (stderr); results (tables, the report
path) are printed to stdout by the commands. :func:`configure` sets the level from
``-q`` / ``-v``: warnings only, warnings and progress (the default), or debug detail too.
:func:`progress` is a tqdm bar on a terminal; when stderr is not a terminal (a log file, a
pipe, a batch job) it logs one line per tenth of the work instead of redrawing a bar
hundreds of times.
"""

from __future__ import annotations

import logging
import sys
import time
from typing import Any

LOGGER = logging.getLogger("riskmpc")


def configure(verbosity: int) -> None:
    """Send the ``riskmpc`` logger's messages to stderr, one line each: ``verbosity`` < 0
    warnings only (``-q``), 0 warnings and progress, > 0 debug detail too (``-v``)."""
    level = logging.WARNING if verbosity < 0 else logging.INFO if verbosity == 0 else logging.DEBUG
    LOGGER.setLevel(level)
    if not any(isinstance(h, _StderrHandler) for h in LOGGER.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        LOGGER.addHandler(handler)
        LOGGER.propagate = False


class _StderrHandler(logging.StreamHandler):
    """A handler that writes to ``sys.stderr`` as it is when a message is written (not
    when the handler was made: a redirected or captured stderr gets the messages)."""

    @property
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, value: Any) -> None:
        pass


class _LineProgress:
    """Progress for a log file: one INFO line each time another tenth of ``total`` is done
    (and at the end), a DEBUG line per item."""

    def __init__(self, total: int, desc: str, unit: str) -> None:
        self.total, self.desc, self.unit, self.n = total, desc, unit, 0
        self._start, self._next = time.monotonic(), 0.1

    def update(self, n: int = 1) -> None:
        self.n += n
        LOGGER.debug("%s: %d/%d %s", self.desc, self.n, self.total, self.unit)
        share = self.n / self.total if self.total else 1.0
        if share >= self._next or self.n == self.total:
            LOGGER.info("%s: %d/%d %s (%.0f%%), %.0f s", self.desc, self.n, self.total,
                        self.unit, 100 * share, time.monotonic() - self._start)
            self._next = (int(share * 10) + 1) / 10

    def write(self, message: str, file: Any = None) -> None:
        LOGGER.warning(message)

    def close(self) -> None:
        pass


class _Silent(_LineProgress):
    def update(self, n: int = 1) -> None:
        self.n += n


def progress(total: int, enabled: bool, desc: str = "episodes", unit: str = "ep") -> Any:
    """A progress display with tqdm's ``update(n)``, ``write(message)`` and ``close()``:
    a bar on a terminal (unless the logger is quiet), log lines otherwise, nothing but
    ``write`` (a warning) when not ``enabled``."""
    if not enabled or not LOGGER.isEnabledFor(logging.INFO):
        return _Silent(total, desc, unit)
    if sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True)
    return _LineProgress(total, desc, unit)
