"""One colour and one place in the order per agent, the same in every run and figure.

Known agents have a fixed colour and rank (:data:`PALETTE`); any other name (a plug-in)
gets a colour from a hash of its name, so it too keeps its colour across runs, and comes
after the known agents, alphabetically. :data:`FLOOR_AGENTS` are references from below
(``random``): plotted, but they do not set a figure's scale.
"""

from __future__ import annotations

import colorsys
import hashlib

#: agent name -> colour, in the order agents are shown.
PALETTE: dict[str, str] = {
    "risk-averse": "#d62728",
    "nominal": "#1f77b4",
    "stochastic": "#2ca02c",
    "tube": "#9467bd",
    "cvar": "#ff7f0e",
    "sac": "#8c564b",
    "risk-averse-ipopt": "#e377c2",
    "oracle": "#333333",
    "random": "#9a9a9a",
}
FLOOR_AGENTS = frozenset({"random"})


def color(agent: str) -> str:
    """The agent's colour as ``#rrggbb``: fixed for known agents, else from a hash of the
    name (a mid-saturation hue, stable across runs and machines)."""
    if agent in PALETTE:
        return PALETTE[agent]
    digest = hashlib.sha256(agent.encode("utf-8")).digest()
    hue = int.from_bytes(digest[:2], "big") / 65536
    r, g, b = colorsys.hsv_to_rgb(hue, 0.55 + digest[2] / 255 * 0.3, 0.55 + digest[3] / 255 * 0.3)
    return f"#{round(r * 255):02x}{round(g * 255):02x}{round(b * 255):02x}"


def ordered(agents: list[str]) -> list[str]:
    """``agents`` in the fixed display order: known agents by :data:`PALETTE` rank, then
    the others alphabetically."""
    rank = {a: i for i, a in enumerate(PALETTE)}
    return sorted(agents, key=lambda a: (rank.get(a, len(rank)), a))
