"""The installed package: one ``riskmpc`` namespace, importable from anywhere, a CLI."""

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.toy_agents  # its runs use toy agents only (conftest.py)

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=120)


def test_installed_package_imports_from_outside_the_checkout(tmp_path):
    code = ("import importlib.util, riskmpc.envs, riskmpc.agents, riskmpc.evaluation\n"
            "import gymnasium as gym\n"
            "env = gym.make('riskmpc/HiddenCartPole-v0'); env.reset(seed=0)\n"
            "print([importlib.util.find_spec(n) is None for n in ('envs', 'agents', 'evaluation')])")
    out = _run(code, tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[True, True, True]"  # no generic top-level module installed


@pytest.mark.slow
def test_wheel_holds_only_the_riskmpc_namespace(tmp_path):
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                            "-q", "-w", str(tmp_path), str(ROOT)], capture_output=True, text=True,
                           timeout=300)
    assert build.returncode == 0, build.stderr
    (wheel,) = tmp_path.glob("riskmpc-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"riskmpc", next(t for t in tops if t.endswith(".dist-info"))}
    assert "riskmpc/envs/cartpole.py" in names and "riskmpc/agents/registry.py" in names
    # the data a non-editable install needs: presets and the shipped SAC policy
    assert {"riskmpc/evaluation/config/presets/default.toml", "riskmpc/evaluation/config/presets/paper.toml",
            "riskmpc/agents/rl/policies/sac_hidden_cartpole.zip"} <= set(names)
    assert not any(n.startswith("riskmpc/tests") for n in names)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "riskmpc.evaluation.cli", *args],
                          capture_output=True, text=True, timeout=120)


def test_cli_help_version_and_agents(capsys):
    from importlib import metadata

    from riskmpc.evaluation.cli import main

    out = _cli("--help")
    assert out.returncode == 0 and "agents" in out.stdout
    out = _cli("--version")
    assert out.returncode == 0 and out.stdout.strip() == f"riskmpc {metadata.version('riskmpc')}"
    # in this process (it imports every agent; `riskmpc agents` as a subprocess: test_plugins)
    assert main(["agents"]) == 0, capsys.readouterr()
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith("random "))
    assert "riskmpc" in line and "ok" in line


def test_cli_without_a_command_prints_help_and_fails():
    out = _cli()
    assert out.returncode == 2 and "usage: riskmpc" in out.stdout
