"""``riskmpc agents``: what is installed, plug-ins included.

An agent's status is ``ok``; ``needs extra E: pip install "riskmpc[E]"`` when it imports but
an extra its entry point declares is not installed (running it would fail on that import);
``DUPLICATE NAME`` or ``BROKEN: ...`` (the exit code is then 1).
"""

from __future__ import annotations

import argparse

from riskmpc.agents.registry import (
    AgentLoadError,
    install_command,
    list_agents,
    load_agent_class,
    missing_extras,
)
from riskmpc.evaluation.config.bounded_text import shorten


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("agents", help="list the installed agents and where they come from",
                              description="List every agent registered in the 'riskmpc.agents' "
                                          "entry-point group, with its distribution, and check "
                                          "that it imports and that the extras it needs are "
                                          "installed.",
                              epilog="exit codes: 0 every agent imports (some may need an extra, "
                                     "named in its status); 1 an agent is broken or its name is "
                                     "registered twice")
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
                    status = f"BROKEN: {shorten(exc.reason)}"
                    problems += 1
                else:
                    status = "; ".join(f"needs extra {e}: {install_command(e, spec.distribution)}"
                                       for e in missing_extras(spec)) or status
            rows.append((name, f"{spec.distribution} {spec.version}", spec.target, status))
    header = ("agent", "package", "target", "status")
    widths = [max(len(r[i]) for r in rows + [header]) for i in range(3)]
    for row in [header] + rows:
        print("  ".join(c.ljust(w) for c, w in zip(row[:3], widths, strict=False)) + "  " + row[3])
    return 1 if problems else 0
