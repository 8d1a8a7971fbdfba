"""The version names the code: setuptools-scm derives it from git at build time, so an
installed (non-editable) copy's ``provenance.json`` carries the commit it was built from,
and ``--resume`` refuses a run written by another build."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from riskmpc.evaluation.results import provenance

from .helpers import EVALUATE, GOOD, TINY_RUN

pytestmark = pytest.mark.toy_agents  # its runs use toy agents only (conftest.py)

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("version, state", [
    ("0.1.dev208+g7104a19b6", {"commit": "7104a19b6", "dirty": False, "source": "build"}),
    ("0.1.dev208+g7104a19b6.d20261222", {"commit": "7104a19b6", "dirty": True,
                                         "source": "build"}),
    ("0.0", None),  # built without git: setuptools-scm's fallback version
    ("0.1.0", None),
])
def test_the_build_commit_is_read_off_the_version(version, state):
    assert provenance.build_state(version) == state


def test_an_installed_copy_records_its_build_commit(monkeypatch):
    monkeypatch.setattr(provenance, "git_state", lambda: None)  # no checkout at hand
    monkeypatch.setattr(provenance.metadata, "version",
                        lambda name: "0.1.dev5+gabc1234" if name == "riskmpc" else "1.0")
    assert provenance.code_state() == {"commit": "abc1234", "dirty": False, "source": "build"}
    assert provenance.session({})["git"]["commit"] == "abc1234"


def test_resume_refuses_a_run_written_by_another_build(run, monkeypatch, capsys):
    from riskmpc.evaluation.cli import main

    sessions = json.loads((run / "provenance.json").read_text())
    sessions["sessions"][-1]["git"] = {"commit": "1111111", "dirty": False, "source": "build"}
    (run / "provenance.json").write_text(json.dumps(sessions))
    capsys.readouterr()
    assert main(EVALUATE + ["--out", "run", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "at commit 1111111 and this is riskmpc" in err and "--force" in err


@pytest.mark.slow  # builds a wheel from a fresh clone (~10-20 s)
def test_a_wheel_built_from_a_clone_names_its_commit(tmp_path):
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs a git checkout of riskmpc")
    pytest.importorskip("setuptools_scm", reason='needs the test extra: pip install -e ".[test]"')
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    head = subprocess.run(["git", "-C", str(clone), "rev-parse", "HEAD"], check=True,
                          capture_output=True, text=True).stdout.strip()
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "--no-build-isolation", "-w", str(tmp_path / "dist"), str(clone)],
                   check=True, capture_output=True, timeout=300)
    (wheel,) = (tmp_path / "dist").glob("riskmpc-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        meta = next(n for n in archive.namelist() if n.endswith(".dist-info/METADATA"))
        version = next(line.split(": ", 1)[1] for line in
                       archive.read(meta).decode().splitlines() if line.startswith("Version: "))
    state = provenance.build_state(version)
    assert state is not None and head.startswith(state["commit"]) and not state["dirty"]


def test_resume_refuses_an_agent_whose_code_changed_unless_forced(tmp_path, monkeypatch,
                                                                  capsys):
    from riskmpc.evaluation.cli import main

    module = tmp_path / "changing_agent.py"
    module.write_text(GOOD)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny.toml").write_text(TINY_RUN.replace('["random"]',
                                                         '["changing_agent:ZeroForce"]'))
    assert main(EVALUATE + ["tiny.toml", "--out", "run"]) == 0
    recorded = json.loads((tmp_path / "run" / "provenance.json").read_text())
    source = recorded["sessions"][-1]["agent_sources"]["changing_agent:ZeroForce"]
    assert source["module"] == "changing_agent" and source["files"] == 1 and source["sha256"]
    assert main(EVALUATE + ["--out", "run", "--resume", "--episodes", "4"]) == 0  # unchanged
    module.write_text(GOOD + "\n# a change\n")
    provenance._files_hash.cache_clear()  # this process hashed the old file
    capsys.readouterr()
    assert main(EVALUATE + ["--out", "run", "--resume", "--episodes", "5"]) == 2
    err = capsys.readouterr().err.strip()
    assert "'changing_agent:ZeroForce'" in err and "changed" in err and "--force" in err
    assert len(err.splitlines()) == 1
    assert main(EVALUATE + ["--out", "run", "--resume", "--episodes", "5", "--force"]) == 0


def test_a_built_in_agent_s_source_covers_the_agents_and_envs_code():
    from riskmpc.agents.mpc import NominalMPC

    source = provenance.agent_source(NominalMPC)
    files = provenance._code_files("riskmpc")
    names = {p.name for p in files}
    assert {"trig.py", "jit.py", "variants.py", "lbfgsb.py", "cartpole.py"} <= names
    assert not any("evaluation" in p.parts for p in files)
    assert source["files"] == len(files) and len(source["sha256"]) == 64
