"""The README's code works: its Python quick start runs, and every ``riskmpc`` command line
in the bash blocks of the README and of ``docs/*.md`` parses with the CLI's own parser.

Parsing is what is checked (no command runs): an unknown command or option, a missing
argument or a value of the wrong type fails, as it would for a reader who copies the line.
"""

from __future__ import annotations

import importlib
import os
import re
import shlex
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))


def code_blocks(text: str, language: str) -> list[str]:
    """The bodies of the fenced ```language blocks of a Markdown ``text``, in order."""
    return re.findall(rf"^```{language}[ \t]*\n(.*?)^```", text, flags=re.M | re.S)


def riskmpc_commands(text: str) -> list[list[str]]:
    """Every ``riskmpc ...`` command of the bash blocks of ``text`` as its argument list
    (without ``riskmpc``): continuation lines joined, comments dropped, and each command of
    a line such as ``pip install ... && riskmpc evaluate`` taken on its own."""
    commands = []
    for block in code_blocks(text, "bash"):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            command: list[str] = []
            for word in [*words, "&&"]:
                if word in ("&&", "||", ";", "|"):
                    if command and command[0] == "riskmpc":
                        commands.append(command[1:])
                    command = []
                else:
                    command.append(word)
    return commands


def cli_parser():
    """The parser of the installed ``riskmpc`` console script (found through its entry
    point, so the test follows the CLI wherever its module lives)."""
    (script,) = metadata.entry_points(group="console_scripts", name="riskmpc")
    module = importlib.import_module(script.module)
    return module.build_parser()


def test_readme_is_a_manual():
    lines = README.read_text().splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines (a manual: <= 250)"
    start = lines.index("```python") + 1
    assert start <= 120, f"the Python quick start starts at line {start} (within 120)"
    hashes = [h for line in lines for h in re.findall(r"\b[0-9a-f]{7,40}\b", line)
              if re.search(r"[0-9]", h) and re.search(r"[a-f]", h)]
    assert not hashes, f"commit hashes in README.md (history goes to CHANGELOG.md): {hashes}"


def test_readme_python_quick_start_runs(tmp_path):
    (quick_start, *_) = code_blocks(README.read_text(), "python")
    script = tmp_path / "quick_start.py"
    script.write_text(quick_start)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, f"README's Python quick start failed:\n{out.stderr}"
    assert out.stdout.strip(), "README's Python quick start printed nothing"


@pytest.mark.parametrize("page", [README, *DOCS], ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_riskmpc_line_parses(page, capsys):
    commands = riskmpc_commands(page.read_text())
    if page == README:
        assert len(commands) >= 10 and ["evaluate"] in commands, commands
    parser = cli_parser()
    bad = []
    for argv in commands:
        try:
            parser.parse_args(argv)
        except SystemExit as exc:
            if exc.code not in (0, None):
                bad.append(f"riskmpc {shlex.join(argv)}: {capsys.readouterr().err.strip()}")
    assert not bad, f"{page.name}: lines that do not parse:\n" + "\n".join(bad)
