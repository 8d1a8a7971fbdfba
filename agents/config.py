"""Config sections: the dataclasses an agent's ``Config`` is made of.

An agent's ``Config`` is one frozen dataclass that inherits the sections it uses (the
planner's, the estimator's, the ambiguity set's, ...), so it holds exactly the keys the
agent reads, each with one default and one check. Every section validates its own fields
in ``__post_init__`` and calls ``super().__post_init__()``, so that a ``Config`` of several
sections checks all of them once (the sections cooperate along the MRO and end in
:class:`ConfigSection`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class ConfigSection:
    """The base of every config section: the end of the ``__post_init__`` chain."""

    def __post_init__(self) -> None:
        """Nothing to check here; sections check their fields and call ``super()``."""


def check(ok: bool | np.bool_, message: str) -> None:
    """Raise ``ValueError(message)`` unless ``ok``."""
    if not ok:
        raise ValueError(message)


def check_int(section: Any, key: str, low: int = 1, high: int | None = None) -> None:
    """``section.key`` must be an integer (not a bool) in ``[low, high]``."""
    value = getattr(section, key)
    check(isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= low,
          f"{key} must be an integer >= {low}, got {value!r}")
    if high is not None:
        check(value <= high, f"{key} must be at most {high} (memory and time grow with it), "
              f"got {value!r}")


def check_number(section: Any, key: str, low: float = 0.0, high: float = math.inf, *,
                 open_low: bool = False, open_high: bool = False) -> None:
    """``section.key`` must be a finite real number (not a bool) within ``low`` and
    ``high`` (each bound included unless ``open_*``)."""
    value = getattr(section, key)
    number = isinstance(value, (int, float, np.floating)) and not isinstance(value, bool)
    inside = number and math.isfinite(value) and (value > low if open_low else value >= low) and (
        value < high if open_high else value <= high)
    if math.isinf(high):
        where = f"{'>' if open_low else '>='} {low:g}"
    else:
        where = f"in {'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"
    check(inside, f"{key} must be a finite number {where}, got {value!r}")


def check_choice(section: Any, key: str, choices: tuple[str, ...]) -> None:
    """``section.key`` must be one of ``choices``."""
    value = getattr(section, key)
    check(value in choices, f"{key} must be one of {choices}, got {value!r}")


def config_fields(config_cls: Any) -> set[str] | None:
    """The config keys of a ``Config`` dataclass (its init fields), or None for anything
    that is not one (see :func:`riskmpc.agents.registry.config_keys` for an agent class)."""
    if config_cls is None or not dataclasses.is_dataclass(config_cls):
        return None
    return {f.name for f in dataclasses.fields(config_cls) if f.init}
