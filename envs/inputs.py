"""Checks of the values a user passes to the envs' ``reset`` (seeds, options, theta),
shared by the single env and the vector env; each raises ``ValueError`` naming the input."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from riskmpc.envs.model import CartPoleParams


def as_seed(seed: Any) -> int | None:
    """``seed`` as an ``int`` (or None); a bool, float or other type is an error."""
    if seed is not None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed must be an integer or None, got {seed!r}")
        seed = int(seed)
    return seed


def reset_options(options: dict[str, Any] | None, allowed: tuple[str, ...]) -> dict[str, Any]:
    """A copy of ``options`` (None: empty), a dict whose keys are all in ``allowed``."""
    if options is not None and not isinstance(options, Mapping):
        raise ValueError(f"reset options must be a dict with the keys "
                         f"{', '.join(repr(a) for a in allowed)}, got {type(options).__name__} "
                         f"{repr(options)[:200]}")
    options = dict(options or {})
    unknown = set(options) - set(allowed)
    if unknown:
        raise ValueError(f"unknown reset option(s) {sorted(unknown)}; "
                         f"allowed: {', '.join(repr(a) for a in allowed)}")
    return options


def as_params(value: Any, name: str) -> CartPoleParams:
    """``value`` (a :class:`CartPoleParams` or a pair (m [kg], l [m])) as
    :class:`CartPoleParams`; ``name`` is the input the error message names."""
    if isinstance(value, CartPoleParams):
        return value
    try:
        m, l = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (mass [kg], length [m]), got {value!r}") from None
    try:
        return CartPoleParams(m, l)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None
