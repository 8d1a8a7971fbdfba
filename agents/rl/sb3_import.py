"""The optional stable-baselines3 import, with an error that names the extra."""

from __future__ import annotations

import importlib
from types import ModuleType

INSTALL_HINT = 'pip install "riskmpc[rl]"'


def import_sb3() -> ModuleType:
    """``stable_baselines3`` (and torch), or an ImportError that says what to install."""
    try:
        return importlib.import_module("stable_baselines3")
    except ImportError as exc:
        raise ImportError(f"the RL baseline needs stable-baselines3 and torch, which are in the "
                          f"'rl' extra: {INSTALL_HINT} (install the CPU build of torch first to "
                          f"avoid pulling CUDA)") from exc
