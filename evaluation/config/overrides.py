"""Preset keys named on the command line: ``--set KEY=VALUE`` and the swept keys of a sweep.

A KEY is a dotted path into the preset's TOML table, applied to the table *before* it is
validated, so every key a preset file may hold can be set, and is checked exactly as the
file's would be:

- ``episodes``, ``seed``, ``max_steps``, ``agents``: top-level keys;
- ``env.noise_std``, ``env.params`` (any ``[env]`` key); ``env.params.m`` and
  ``env.params.l`` set one component of a fixed ``params = [m, l]``;
- ``agent.NAME.KEY``: key KEY of table ``[agent.NAME]`` (NAME may hold dots, e.g. a
  ``module.sub:Class`` name: the last component is the key);
- ``agents-common.KEY``: key KEY of ``[agents-common]``.

VALUE is a TOML value (``0.02``, ``[0.2, 0.5]``, ``true``, ``"paper"``); a bare word that is
not TOML (``paper``, ``prior``) is taken as that string.
"""

from __future__ import annotations

import copy
import re
import sys
from typing import Any

from riskmpc.evaluation.config.bounded_text import NestingError, loads_toml, quote

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

#: The true theta (m [kg], l [m]) of the shipped presets (the paper states none): a
#: preset's ``env.params`` when it gives none.
PAPER_THETA = (0.2, 0.5)

#: ``env.params.m`` / ``env.params.l``: the index of the component in ``params = [m, l]``.
PARAM_COMPONENTS = {"m": 0, "l": 1}
_BARE_WORD = re.compile(r"[A-Za-z_][A-Za-z0-9_.:-]*")


class OverrideError(ValueError):
    """A ``KEY=VALUE`` cannot be applied; the message says why and what is allowed."""


def parse_value(text: str, key: str) -> Any:
    """The one TOML value ``text`` (a bare word that is no TOML value: that string); text
    after the value (a newline, another key or table) and nesting deeper than
    :data:`~riskmpc.evaluation.config.bounded_text.MAX_DEPTH` are errors."""
    if "\n" in text or "\r" in text:
        raise OverrideError(f"{key}={quote(text)}: a value is one line; text after it (a "
                            "newline) is not allowed")
    try:
        parsed = loads_toml(f"v = {text}")
    except tomllib.TOMLDecodeError:
        if _BARE_WORD.fullmatch(text.strip()):
            return text.strip()
        raise OverrideError(f"{key}={quote(text)} is not one TOML value (numbers, true/false, "
                            "\"strings\", [lists])") from None
    except NestingError as exc:
        raise OverrideError(f"{key}: the value is {exc}") from None
    if set(parsed) != {"v"}:
        raise OverrideError(f"{key}={quote(text)}: text after the value; give one value")
    return parsed["v"]


def split_assignment(text: str, option: str = "--set") -> tuple[str, str]:
    """``("KEY", "VALUE")`` of ``"KEY=VALUE"``."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip() or not value.strip():
        raise OverrideError(f"{option} {quote(text)}: expected KEY=VALUE, e.g. env.noise_std=0.02")
    return key.strip(), value.strip()


def key_path(key: str) -> tuple[str, ...]:
    """The table path of ``key`` (see the module docstring), e.g.
    ``agent.ra-99.coverage -> ("agent", "ra-99", "coverage")``."""
    parts = key.split(".")
    if not all(parts):
        raise OverrideError(f"{key!r} is not a preset key: empty component")
    if parts[0] == "agent":
        if len(parts) < 3:
            raise OverrideError(f"{key!r}: an agent key is agent.NAME.KEY, e.g. "
                                "agent.risk-averse.coverage")
        return ("agent", ".".join(parts[1:-1]), parts[-1])
    return tuple(parts)


def set_key(raw: dict[str, Any], key: str, value: Any) -> None:
    """Set ``key`` (a dotted path) to ``value`` in the raw preset table ``raw``, in place."""
    path = key_path(key)
    if path[:2] == ("env", "params") and len(path) == 3:
        _set_param_component(raw, key, path[2], value)
        return
    table = raw
    for depth, part in enumerate(path[:-1]):
        child = table.setdefault(part, {})
        if not isinstance(child, dict):
            where = ".".join(path[:depth + 1])
            raise OverrideError(f"{key}: {where} is {child!r}, not a table")
        table = child
    table[path[-1]] = value


def apply_overrides(raw: dict[str, Any], assignments: list[str]) -> dict[str, Any]:
    """A copy of ``raw`` with every ``"KEY=VALUE"`` of ``assignments`` applied in order."""
    out = copy.deepcopy(raw)
    for text in assignments:
        key, value = split_assignment(text)
        set_key(out, key, parse_value(value, key))
    return out


def _set_param_component(raw: dict[str, Any], key: str, component: str, value: Any) -> None:
    if component not in PARAM_COMPONENTS:
        raise OverrideError(f"{key}: env.params has the components m and l "
                            "(env.params.m, env.params.l)")
    env = raw.setdefault("env", {})
    if not isinstance(env, dict):
        raise OverrideError(f"{key}: env is {env!r}, not a table")

    params = env.get("params", list(PAPER_THETA))
    if not isinstance(params, list) or len(params) != 2:
        raise OverrideError(f"{key}: needs a fixed env.params = [m, l] to change one "
                            f"component, the preset has {params!r}; set env.params=[m, l] "
                            "first or sweep both components")
    params = list(params)
    params[PARAM_COMPONENTS[component]] = value
    env["params"] = params
