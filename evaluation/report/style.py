"""One colour and one place in the order per agent, the same in every run and figure.

Known agents have a fixed colour and rank (:data:`PALETTE`); any other name (a plug-in)
gets one of the :data:`EXTRA` colours, none of them a built-in's, picked by a hash of its
name (so it keeps its colour across runs), the next free one when another plug-in of the
same figure has it (:func:`colors`); plug-ins come after the known agents,
alphabetically. :data:`FLOOR_AGENTS` are references from below (``random``): plotted, but
they do not set a figure's scale.
"""

from __future__ import annotations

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


#: the plug-ins' colours: distinct from every :data:`PALETTE` colour and from each other
EXTRA = ("#17becf", "#bcbd22", "#7f3c8d", "#11a579", "#f2b701", "#e73f74", "#3969ac",
         "#80ba5a", "#a5aa99", "#008695")


def _slot(agent: str) -> int:
    return int.from_bytes(hashlib.sha256(agent.encode("utf-8")).digest()[:4], "big") % len(EXTRA)


def color(agent: str) -> str:
    """The agent's colour as ``#rrggbb``: fixed for known agents, else the :data:`EXTRA`
    colour of its name's hash (:func:`colors` keeps plug-ins of one figure apart)."""
    return PALETTE.get(agent) or EXTRA[_slot(agent)]


def colors(agents: list[str]) -> dict[str, str]:
    """A colour per agent of one figure: the known ones' own, the plug-ins' from
    :data:`EXTRA` by hash, moving to the next free colour on a clash (in display order;
    with more plug-ins than colours they repeat)."""
    out: dict[str, str] = {}
    taken: set[int] = set()
    for agent in ordered(agents):
        if agent in PALETTE:
            out[agent] = PALETTE[agent]
            continue
        slot = _slot(agent)
        for step in range(len(EXTRA)):
            if (slot + step) % len(EXTRA) not in taken:
                slot = (slot + step) % len(EXTRA)
                break
        taken.add(slot)
        out[agent] = EXTRA[slot]
    return out


def ordered(agents: list[str]) -> list[str]:
    """``agents`` in the fixed display order: known agents by :data:`PALETTE` rank, then
    the others alphabetically."""
    rank = {a: i for i, a in enumerate(PALETTE)}
    return sorted(agents, key=lambda a: (rank.get(a, len(rank)), a))
