"""Plug-ins end to end: a throw-away distribution registers agents in the
``riskmpc.agents`` entry-point group; the CLI lists and runs them, a broken one fails
alone with its name, and two agents with one name are reported."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from .helpers import GOOD, install_distribution

pytestmark = pytest.mark.toy_agents  # its runs use toy agents only (conftest.py)

BROKEN = "raise ImportError('this plug-in needs a package that is not installed')\n"
TINY = 'episodes = 2\nmax_steps = 10\n[env]\nparams = "prior"\n'


@pytest.fixture()
def site(tmp_path):
    """A folder on the subprocesses' PYTHONPATH holding three throw-away distributions."""
    install_distribution(tmp_path, "riskmpc-zero", {"zero": "riskmpc_zero:ZeroForce"},
                         {"riskmpc_zero": GOOD})
    install_distribution(tmp_path, "riskmpc-broken", {"broken": "riskmpc_broken:Agent"},
                         {"riskmpc_broken": BROKEN})
    install_distribution(tmp_path, "riskmpc-twin-a", {"twin": "riskmpc_zero:ZeroForce"})
    install_distribution(tmp_path, "riskmpc-twin-b", {"twin": "riskmpc_zero:ZeroForce"})
    (tmp_path / "tiny.toml").write_text(TINY)
    return tmp_path


def riskmpc(site, *args):
    env = dict(os.environ, PYTHONPATH=str(site))
    return subprocess.run([sys.executable, "-m", "riskmpc.evaluation.cli", *args], cwd=site,
                          env=env, capture_output=True, text=True, timeout=120)


def test_agents_lists_plugins_and_reports_problems(site):
    res = riskmpc(site, "agents")
    assert res.returncode == 1  # a broken plug-in and a duplicate name are problems
    lines = {line.split()[0]: line for line in res.stdout.splitlines()[1:]}
    assert "riskmpc-zero 0.0" in lines["zero"] and lines["zero"].endswith("ok")
    assert "BROKEN" in lines["broken"]
    assert "needs a package that is not installed" in lines["broken"]
    twins = [line for line in res.stdout.splitlines() if line.startswith("twin")]
    assert len(twins) == 2 and all("DUPLICATE NAME" in t for t in twins)
    assert lines["random"].endswith("ok")


@pytest.mark.slow  # the default suite runs a plug-in beside broken ones (below)
def test_evaluate_runs_a_plugin(site):
    res = riskmpc(site, "evaluate", "tiny.toml", "--agents", "zero", "--out", "run",
                  "--no-figures")
    assert res.returncode == 0, res.stderr
    records = [json.loads(l) for l in (site / "run" / "results.jsonl").read_text().splitlines()]
    assert {(r["agent"], r["status"]) for r in records} == {("zero", "ok")}
    assert all(r["metrics"]["total_cost"] > 0 for r in records)


def test_a_broken_plugin_fails_alone_with_its_name(site):
    res = riskmpc(site, "evaluate", "tiny.toml", "--agents", "zero,broken,twin", "--out", "run",
                  "--no-figures", "--workers", "2")
    assert res.returncode == 1
    assert "agent 'broken' (riskmpc_broken:Agent from riskmpc-broken) failed to load" in res.stderr
    assert "agent name 'twin' is registered more than once" in res.stderr
    records = [json.loads(l) for l in (site / "run" / "results.jsonl").read_text().splitlines()]
    status = {(r["agent"], r["episode"]): r for r in records}
    assert len(status) == 6
    assert all(status["zero", e]["status"] == "ok" for e in range(2))
    for e in range(2):
        assert status["broken", e]["error"].startswith(
            "agent 'broken' (riskmpc_broken:Agent from riskmpc-broken) failed to load: ")
        assert "riskmpc-twin-a" in status["twin", e]["error"]
        assert "riskmpc-twin-b" in status["twin", e]["error"]


def test_the_probe_imports_from_this_process_sys_path(tmp_path, monkeypatch):
    """A folder put on ``sys.path`` by a program (or a test), not on ``PYTHONPATH``, holds a
    ``module:Class`` for the probe process too."""
    from riskmpc.agents.registry import _IMPORT_PROBE, probe

    (tmp_path / "only_on_sys_path.py").write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert probe(_IMPORT_PROBE, ("only_on_sys_path:X",), "importing it") is None
    assert "ModuleNotFoundError" in probe(_IMPORT_PROBE, ("not_anywhere:X",), "importing it")
