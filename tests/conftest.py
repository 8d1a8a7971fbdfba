"""Session set-up: one numba cache for the whole test session, compiled cold once.

``NUMBA_CACHE_DIR`` is set, before any test imports numba, to a fresh folder of this
session (its subprocesses inherit it), and the cold-versus-warm reproducibility test runs
first: its first ``riskmpc evaluate`` compiles every kernel into that empty folder, the
compilation every later test (and its subprocesses) then loads. So the suite compiles the
kernels once, not once for the session and again for that test.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

SESSION_CACHE = Path(tempfile.mkdtemp(prefix="riskmpc-numba-cache-"))
os.environ["NUMBA_CACHE_DIR"] = str(SESSION_CACHE)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Run the reproducibility test before any test that compiles a kernel."""
    first = [i for i in items if i.module.__name__.endswith("test_reproducibility")]
    items[:] = first + [i for i in items if i not in first]
