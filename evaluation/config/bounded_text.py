"""Text read from users and folders, bounded: nesting depth of TOML and JSON, and the
length of a bad value quoted back in an error.

- **Depth.** A TOML preset, a ``--set`` / ``--values`` value, a ``config.json``,
  ``sweep.json`` or ``results.jsonl`` line nested deeper than :data:`MAX_DEPTH` arrays or
  tables is refused with a ``ValueError`` that says so (never a ``RecursionError``).
- **Quotes.** An error quotes a value or a message through :func:`shorten`: at most
  about :data:`QUOTE_CHARS` characters from each end, so a 100 MB bad value gives a line,
  not a 100 MB report.
"""

from __future__ import annotations

import json
import sys
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

#: Deepest nesting of arrays and tables (objects) a TOML or JSON text may have.
MAX_DEPTH = 32
#: Characters kept from each end of a long quoted value.
QUOTE_CHARS = 200


class NestingError(ValueError):
    """A TOML or JSON text nests deeper than :data:`MAX_DEPTH`."""


def cut(text: str, keep: int = QUOTE_CHARS) -> str:
    """``text`` with its middle cut when it is longer than ``3 * keep`` characters."""
    if len(text) <= 3 * keep:
        return text
    return f"{text[:keep]} ...[{len(text) - 2 * keep} characters cut]... {text[-keep:]}"


def shorten(text: str, keep: int = QUOTE_CHARS) -> str:
    """``text`` on one line (newlines shown as ``\\n``), cut as :func:`cut` does."""
    return cut(text.replace("\r", "\\r").replace("\n", "\\n"), keep)


def quote(value: Any) -> str:
    """``repr(value)``, shortened (see :func:`shorten`)."""
    return shorten(repr(value))


def depth(value: Any) -> int:
    """How deep lists, tuples and dicts nest in ``value`` (0 for a scalar), found without
    recursion."""
    deepest, todo = 0, [(value, 0)]
    while todo:
        item, level = todo.pop()
        if isinstance(item, dict):
            item = list(item.values())
        if isinstance(item, (list, tuple)):
            deepest = max(deepest, level + 1)
            if level + 1 > MAX_DEPTH:
                return level + 1
            todo += [(v, level + 1) for v in item]
    return deepest


def _bounded(parse: Any, text: Any) -> Any:
    try:
        value = parse(text)
    except RecursionError:
        raise NestingError(f"nested deeper than {MAX_DEPTH} levels of arrays or tables") from None
    if depth(value) > MAX_DEPTH:
        raise NestingError(f"nested deeper than {MAX_DEPTH} levels of arrays or tables")
    return value


def loads_toml(text: str) -> dict[str, Any]:
    """``tomllib.loads(text)``, refusing nesting deeper than :data:`MAX_DEPTH`
    (:class:`NestingError`; ``tomllib.TOMLDecodeError`` as ever)."""
    return _bounded(tomllib.loads, text)


def loads_json(text: str | bytes) -> Any:
    """``json.loads(text)``, refusing nesting deeper than :data:`MAX_DEPTH`
    (:class:`NestingError`, a ``ValueError`` as ``json.JSONDecodeError`` is)."""
    return _bounded(json.loads, text)
