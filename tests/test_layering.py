"""Dependencies point one way: envs <- agents <- evaluation (read off the source with ast).

Every import counts, including those inside functions and ``importlib.import_module``
calls with a literal name, so a lazy import cannot hide a wrong-way dependency.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: source folder -> its package, as mapped in pyproject.toml
PACKAGES = {"envs": "riskmpc.envs", "agents": "riskmpc.agents",
            "evaluation": "riskmpc.evaluation"}
FORBIDDEN = {"envs": ("riskmpc.agents", "riskmpc.evaluation"),
             "agents": ("riskmpc.evaluation",)}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = [PACKAGES[rel.parts[0]], *rel.parts[1:]]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """``(line, absolute module name)`` of every import in ``source`` (of module ``module``)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")[: len(module.split(".")) - node.level + is_package]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found += [(node.lineno, name)] + [(node.lineno, f"{name}.{a.name}")
                                              for a in node.names]
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            found.append((node.lineno, node.args[0].value))
    return found


def _is_within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def test_the_scanner_sees_lazy_relative_and_dynamic_imports():
    source = ("def f():\n    from riskmpc.evaluation import metrics\n"
              "import importlib\nimportlib.import_module('riskmpc.evaluation.results.store')\n"
              "from ..evaluation import trajectory\n")
    names = [n for _, n in imported_modules(source, "riskmpc.agents.x")]
    assert "riskmpc.evaluation" in names and "riskmpc.evaluation.results.store" in names
    assert "riskmpc.evaluation.trajectory" in names
    assert [n for _, n in imported_modules("from . import y\n", "riskmpc.agents",
                                           is_package=True)][0] == "riskmpc.agents"


@pytest.mark.parametrize("folder", sorted(FORBIDDEN))
def test_lower_layers_import_nothing_from_higher_ones(folder: str):
    files = sorted((ROOT / folder).rglob("*.py"))
    assert files, f"no sources under {ROOT / folder}"
    wrong = [f"{path.relative_to(ROOT)}:{line}: {name}"
             for path in files
             for line, name in imported_modules(path.read_text(), _module_name(path),
                                                path.name == "__init__.py")
             if any(_is_within(name, bad) for bad in FORBIDDEN[folder])]
    assert not wrong, f"{folder}/ must not import {FORBIDDEN[folder]}:\n" + "\n".join(wrong)


def test_help_does_not_load_the_rl_package():
    code = ("import sys\nfrom riskmpc.evaluation.cli import build_parser\nbuild_parser()\n"
            "print(sorted(m for m in sys.modules if m.startswith('riskmpc.agents.rl')))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"
