"""Type-check the riskmpc package with mypy (settings: ``[tool.mypy]`` in pyproject.toml).

pyproject's package-dir mapping (``riskmpc-root/`` is ``riskmpc``, ``envs/`` is ``riskmpc.envs``,
...) is invisible to mypy in a checkout and hidden behind the editable install's import
hook. So the packages' files are copied into ``build/mypy/`` in their installed layout
(from ``[tool.setuptools]``'s ``packages`` and ``package-dir``), mypy checks that copy, and
the paths it reports are mapped back to the checkout's files. Arguments go to mypy.

    python .ci/mypy.py
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
TREE = Path("build", "mypy")  # relative to ROOT, as mypy reports it


def main() -> int:
    setup = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    package_dir: dict[str, str] = setup.get("package-dir", {})

    def source(package: str) -> Path:
        """The checkout's folder of ``package`` (setuptools: the longest mapped prefix)."""
        parts = package.split(".")
        for i in range(len(parts), 0, -1):
            if ".".join(parts[:i]) in package_dir:
                return Path(package_dir[".".join(parts[:i])], *parts[i:])
        return Path(package_dir.get("", ""), *parts)

    shutil.rmtree(ROOT / TREE, ignore_errors=True)
    back = []  # (copy's folder, checkout's folder), the deepest first
    for package in setup["packages"]:
        copy = TREE.joinpath(*package.split("."))
        (ROOT / copy).mkdir(parents=True)
        for file in (ROOT / source(package)).iterdir():
            if file.suffix in (".py", ".pyi") or file.name == "py.typed":
                shutil.copy2(file, ROOT / copy / file.name)  # the mtime too: mypy's cache
        back.append((f"{copy.as_posix()}/", f"{source(package).as_posix()}/"))
    back.sort(key=lambda pair: -len(pair[0]))
    top = sorted({package.split(".")[0] for package in setup["packages"]})
    run = subprocess.run([sys.executable, "-m", "mypy", "--config-file", "pyproject.toml",
                          *(str(TREE / name) for name in top), *sys.argv[1:]],
                         cwd=ROOT, stdout=subprocess.PIPE, text=True)
    for line in run.stdout.splitlines():
        for copy, checkout in back:
            if line.startswith(copy) and "/" not in line[len(copy):].split(":")[0]:
                line = checkout + line[len(copy):]
                break
        print(line)
    return run.returncode


if __name__ == "__main__":
    sys.exit(main())
