"""``riskmpc agents``: what is installed, plug-ins included."""

from __future__ import annotations

import argparse

from riskmpc.agents.registry import AgentLoadError, list_agents, load_agent_class


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("agents", help="list the installed agents and where they come from",
                              description="List every agent registered in the 'riskmpc.agents' "
                                          "entry-point group, with its distribution, and check "
                                          "that it imports.")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    problems = 0
    rows = []
    for name, specs in list_agents().items():
        for spec in specs:
            status = "ok"
            if len(specs) > 1:
                status = "DUPLICATE NAME"
                problems += 1
            else:
                try:
                    load_agent_class(name)
                except AgentLoadError as exc:
                    cause = exc.__cause__ or exc
                    status = f"BROKEN: {type(cause).__name__}: {cause}"
                    problems += 1
            rows.append((name, f"{spec.distribution} {spec.version}", spec.target, status))
    header = ("agent", "package", "target", "status")
    widths = [max(len(r[i]) for r in rows + [header]) for i in range(3)]
    for row in [header] + rows:
        print("  ".join(c.ljust(w) for c, w in zip(row[:3], widths)) + "  " + row[3])
    return 1 if problems else 0
