"""The kernel registry of :mod:`riskmpc.jit`: every module that makes kernels is known to
the warm-up, and the warm-up compiles every kernel they make."""

from __future__ import annotations

import ast
import os
from pathlib import Path

import pytest

from riskmpc import jit as jit_module
from riskmpc.evaluation.run.warmup import KERNEL_MODULES

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

ROOT = Path(__file__).resolve().parents[1]
#: source folder -> its package, as mapped in pyproject.toml
PACKAGES = {"riskmpc-root": "riskmpc", "envs": "riskmpc.envs", "agents": "riskmpc.agents",
            "evaluation": "riskmpc.evaluation"}


def _imports_the_decorator(path: Path) -> bool:
    """Whether ``path`` imports :func:`riskmpc.jit.jit` (``from riskmpc.jit import jit``)."""
    return any(isinstance(node, ast.ImportFrom) and node.module == "riskmpc.jit"
               and any(alias.name == "jit" for alias in node.names)
               for node in ast.walk(ast.parse(path.read_text())))


def test_the_warm_up_knows_every_module_that_makes_kernels():
    found = {".".join([package, *path.relative_to(ROOT / folder).with_suffix("").parts])
             for folder, package in PACKAGES.items()
             for path in (ROOT / folder).rglob("*.py") if _imports_the_decorator(path)}
    assert found == set(KERNEL_MODULES)


def test_the_session_warm_up_compiled_every_registered_kernel(session_kernels):
    assert session_kernels == []  # the warm-up's runs reach every kernel of jit_module.KERNELS


def test_jit_registers_its_kernels():
    before = len(jit_module.KERNELS)

    def twice(x):
        return 2 * x

    kernel = jit_module.jit(twice)
    helper = jit_module.jit(inline=True)(twice)
    made = [(k.dispatcher, k.inline) for k in jit_module.KERNELS[before:]]
    assert made == [(kernel, False), (helper, True)]
    assert jit_module.KERNELS[before].name == f"{__name__}.{twice.__qualname__}"
    assert jit_module.KERNELS[before].name in jit_module.uncompiled()  # never called
    del jit_module.KERNELS[before:]  # the registry holds riskmpc's kernels only


def test_the_cache_folder_is_named_by_the_kernel_sources(tmp_path):
    import numba

    from riskmpc import jit

    folder = f"riskmpc-{jit.source_hash()}"
    numba.core.config.reload_config()  # as numba does when the environment changes
    assert os.path.basename(numba.config.CACHE_DIR) == folder
    assert os.path.basename(os.environ["NUMBA_CACHE_DIR"]) == folder
    assert jit._cache_dir() == os.environ["NUMBA_CACHE_DIR"]  # a child process: the same folder
    top, package = tmp_path / "top", tmp_path / "pkg" / "sub"
    package.mkdir(parents=True)
    top.mkdir()
    (top / "kernels.py").write_text("x = 1\n")
    (package / "callee.py").write_text("y = 2\n")
    before = jit.source_hash([top, tmp_path / "pkg"])
    assert jit.source_hash([top, tmp_path / "pkg"]) == before
    (package / "callee.py").write_text("y = 3\n")  # a callee in another file changes
    assert jit.source_hash([top, tmp_path / "pkg"]) != before
