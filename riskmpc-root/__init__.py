"""riskmpc: learning-based, risk-averse MPC on a cart-pole whose pole mass and length are
hidden.

Subpackages (imported on demand): :mod:`riskmpc.envs` (the plant and its Gymnasium
environment), :mod:`riskmpc.agents` (the Agent protocol and registry, estimation, MPC,
RL) and :mod:`riskmpc.evaluation` (the harness and the ``riskmpc`` command line).
``python -m riskmpc`` runs that command line.
"""

from __future__ import annotations

from importlib import metadata

#: The installed distribution's version (``pyproject.toml`` is its one source).
__version__: str = metadata.version("riskmpc")
