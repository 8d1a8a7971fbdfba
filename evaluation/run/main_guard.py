"""The check that a script starting worker processes guards its call with ``if __name__ == "__main__":``.

Worker processes of the ``process`` backend, of a local Dask cluster and of a parallel
report import the main module of the process that starts them again (multiprocessing's
``forkserver`` and ``spawn`` start methods do, as ``__mp_main__``, so that what it defines
can be unpickled there). A script that calls riskmpc at its top level outside that guard
would run again in every worker, and every worker would die starting a run of its own:
``worker died: exit code 1`` on every episode. :func:`check_main_guard` says so in one
line instead, before anything runs: :func:`~riskmpc.evaluation.run.backends.check_backend`
calls it for every backend but ``serial`` (a remote Dask cluster's run still makes its
report here) and :func:`~riskmpc.evaluation.run.backends.call_runner` for a report on
more than one process.
"""

from __future__ import annotations

import ast
import functools
import inspect
import sys
from pathlib import Path


def check_main_guard(what: str) -> None:
    """Raise ``ValueError`` if this call comes from the top level of the main module's
    source outside an ``if __name__ == "__main__":`` block; ``what`` names the processes
    about to start, for the message. A main module that the workers do not import again
    passes: one without a source file (``python -c``, an interactive session, a notebook)
    and a package's ``__main__`` run by ``python -m`` (as multiprocessing decides); so does
    one whose source cannot be read or parsed."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if main is None or not isinstance(path, str):
        return
    name = getattr(getattr(main, "__spec__", None), "name", None) or ""
    if name == "__main__" or name.endswith(".__main__"):  # `python -m pkg`: not imported again
        return
    frame = inspect.currentframe()
    while frame is not None and not (frame.f_globals is main.__dict__
                                     and frame.f_code.co_name == "<module>"):
        frame = frame.f_back
    if frame is None or _guarded(path, frame.f_lineno):
        return
    raise ValueError(f"{path} calls riskmpc outside `if __name__ == \"__main__\":` (line "
                     f"{frame.f_lineno}); {what} import that script again and would run it "
                     "again: put the call under that guard (or stay in one process: "
                     "--backend serial, or --workers 1 for a report)")


@functools.lru_cache(maxsize=16)
def _guarded(path: str, line: int) -> bool:
    """Whether ``line`` of the Python source ``path`` lies in the body of an ``if __name__
    == "__main__":`` (True, too, when the source cannot be read or parsed)."""
    try:
        tree = ast.parse(Path(path).read_text(encoding="utf-8"), filename=path)
    except (OSError, SyntaxError, UnicodeDecodeError, ValueError):
        return True
    body: list[ast.stmt] = tree.body
    while True:
        node = next((n for n in body if n.lineno <= line <= (n.end_lineno or n.lineno)), None)
        if node is None:
            return False
        if isinstance(node, ast.If) and _is_main_test(node.test) and any(
                n.lineno <= line <= (n.end_lineno or n.lineno) for n in node.body):
            return True
        body = [child for child in ast.iter_child_nodes(node) if isinstance(child, ast.stmt)]


def _is_main_test(test: ast.expr) -> bool:
    """``__name__ == "__main__"`` (either way round)."""
    if not (isinstance(test, ast.Compare) and len(test.ops) == 1
            and isinstance(test.ops[0], ast.Eq)):
        return False
    sides = {ast.dump(test.left), ast.dump(test.comparators[0])}
    return sides == {ast.dump(ast.Name("__name__", ast.Load())),
                     ast.dump(ast.Constant("__main__"))}
