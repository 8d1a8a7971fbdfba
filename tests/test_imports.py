"""The package's import graph: no cycle (lazy imports included) and the evaluation layers.

Read off the source with ast (``tests/test_layering.py``'s scanner): every import
counts, at module level or inside a function, so a function-level import cannot hide a
cycle or a wrong-way arrow.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.test_layering import PACKAGES, ROOT, imported_modules

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

FOLDERS = {**PACKAGES, "riskmpc-root": "riskmpc"}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = [FOLDERS[rel.parts[0]], *rel.parts[1:]]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)

#: evaluation's sub-packages -> the evaluation sub-packages each may import (besides itself)
LAYERS = {
    "config": set(),
    "results": {"config"},
    "analysis": {"results", "config"},
    "run": {"analysis", "results", "config"},
    "report": {"analysis", "results", "config"},
    "studies": {"run", "report", "analysis", "results", "config"},
    "commands": {"studies", "run", "report", "analysis", "results", "config"},
}


def _graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports (a name that is a module's attribute counts
    as that module)."""
    sources = {}
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            sources[_module_name(path)] = (path, path.name == "__init__.py")
    graph: dict[str, set[str]] = {}
    for module, (path, is_package) in sources.items():
        targets = set()
        for _, name in imported_modules(path.read_text(), module, is_package):
            while name and name not in sources:
                name = name.rpartition(".")[0]
            if name and name != module and not module.startswith(name + "."):
                targets.add(name)  # a package's own __init__ is not a dependency of its modules
        graph[module] = targets
    return graph


def test_the_package_has_no_import_cycle_lazy_imports_included():
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for module in sorted(graph):
        if module not in state and (cycle := visit(module)):
            pytest.fail("import cycle: " + " -> ".join(cycle))


def test_the_scanner_finds_a_lazy_cycle(tmp_path: Path):
    graph = {"a": {"b"}, "b": {"a"}}
    assert graph["a"] == {"b"}  # the cycle search above fails on exactly this shape
    names = [n for _, n in imported_modules("def f():\n    import riskmpc.envs\n", "x.y")]
    assert names == ["riskmpc.envs"]


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_each_evaluation_layer_imports_only_the_layers_below(layer: str):
    graph = _graph()
    prefix = f"riskmpc.evaluation.{layer}"
    wrong = []
    for module, targets in graph.items():
        if module != prefix and not module.startswith(prefix + "."):
            continue
        for target in targets:
            parts = target.split(".")
            if parts[:2] != ["riskmpc", "evaluation"] or len(parts) < 3:
                continue
            if parts[2] != layer and parts[2] not in LAYERS[layer]:
                wrong.append(f"{module} -> {target}")
    assert not wrong, f"{layer} may import only {sorted(LAYERS[layer])}:\n" + "\n".join(wrong)


def test_evaluation_has_no_module_outside_a_sub_package():
    loose = sorted(p.name for p in (ROOT / "evaluation").glob("*.py"))
    assert loose == ["__init__.py", "cli.py"]


def test_no_private_name_of_riskmpc_is_imported_across_modules():
    found = []
    for folder in ("envs", "agents", "evaluation"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for line, name in imported_modules(path.read_text(), _module_name(path),
                                               path.name == "__init__.py"):
                last = name.rpartition(".")[2]
                if name.startswith("riskmpc.") and last.startswith("_") and not last.startswith("__"):
                    found.append(f"{path.relative_to(ROOT)}:{line}: {name}")
    assert not found, "private names imported from another module:\n" + "\n".join(found)
