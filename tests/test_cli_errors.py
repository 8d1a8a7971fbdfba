"""Errors a user meets before anything runs: one line naming the fix, a documented exit
code. A missing extra (``--backend dask`` without ``cluster``; an agent whose entry point
declares an extra that is not installed), a ``--resume`` that contradicts the run and a
script that starts worker processes without ``if __name__ == "__main__":``."""

from __future__ import annotations

import subprocess
import sys

import pytest

from riskmpc.agents.registry import list_agents, missing_extras
from riskmpc.evaluation.cli import main
from riskmpc.evaluation.run import main_guard

from .helpers import EVALUATE, GOOD, install_distribution

pytestmark = pytest.mark.toy_agents  # its runs use toy agents only (conftest.py)


def test_dask_backend_without_the_cluster_extra_is_one_line_and_exit_2(tmp_path, monkeypatch,
                                                                        capsys):
    for module in ("dask", "dask.distributed"):
        monkeypatch.setitem(sys.modules, module, None)  # import fails as if not installed
    out = tmp_path / "run"
    code = main(["evaluate", "--agents", "random", "--episodes", "1", "--backend", "dask",
                 "--no-figures", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err == ("riskmpc evaluate: error: --backend dask needs the 'cluster' extra: "
                   'pip install "riskmpc[cluster]"\n')
    assert not out.exists()  # nothing ran


@pytest.mark.parametrize("options, blamed, shown", [
    # the PRESET was named, --agents never passed: the preset is to blame, not --agents
    (["paper"], "PRESET paper", "it differs in agents (the run's: ['random']), max_steps "
                                "(the run's: 5), name (the run's: 'tiny') and 5 more;"),
    (["--agents", "nominal"], "--agents", "agents (the run's: ['random'])"),
    (["tiny.toml", "--set", "env.noise_std=0.02"], "--set env.noise_std",
     "env.noise_std (the run's: 0.01)"),
])
def test_a_resume_conflict_names_the_option_and_key_in_one_short_line(run, capsys, options,
                                                                      blamed, shown):
    capsys.readouterr()
    assert main(EVALUATE + ["--out", "run", "--resume", *options]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"riskmpc evaluate: error: {blamed} contradicts the run in run: ")
    assert shown in err
    assert err.count("\n") == 1 and len(err) < 300


def test_agents_says_which_extra_an_agent_needs(tmp_path, monkeypatch, capsys):
    info = install_distribution(tmp_path, "riskmpc-needy",
                                {"needy": "riskmpc_needy:ZeroForce [gpu]",
                                 "content": "riskmpc_needy:ZeroForce [np]"},
                                {"riskmpc_needy": GOOD})
    with open(info / "METADATA", "a") as fh:  # extra gpu is missing, extra np is installed
        fh.write("Provides-Extra: gpu\nRequires-Dist: riskmpc-no-such-package>=1; "
                 'extra == "gpu"\nProvides-Extra: np\nRequires-Dist: numpy; extra == "np"\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    specs = {name: s[0] for name, s in list_agents().items()}
    assert specs["needy"].target == "riskmpc_needy:ZeroForce" and specs["needy"].extras == ("gpu",)
    assert missing_extras(specs["needy"]) == ["gpu"] and missing_extras(specs["content"]) == []
    assert main(["agents"]) == 0  # an extra left out is a choice, not a broken install
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()[1:]}
    assert rows["needy"].endswith('needs extra gpu: pip install "riskmpc-needy[gpu]"')
    assert rows["content"].endswith("ok") and rows["random"].endswith("ok")


def test_the_casadi_peer_declares_the_bench_extra():
    spec = list_agents()["risk-averse-ipopt"][0]
    assert spec.extras == ("bench",)
    assert spec.target == "riskmpc.agents.mpc.peer_casadi:RiskAverseIpoptMPC"


def _script(tmp_path, body: str):
    path = tmp_path / "study.py"
    path.write_text("import sys\n\nfrom riskmpc.evaluation.cli import main\n\n" + body)
    return path


RUN = ('main(["evaluate", "--agents", "random", "--episodes", "1", "--no-figures", '
       '"--no-progress", "-q", "--out", "run"])')


def test_a_script_without_the_main_guard_is_one_line_and_exit_2_before_anything_runs(tmp_path):
    """The process backend's workers import the main module again: an unguarded call
    would run in every worker and every episode would fail as "worker died"."""
    script = _script(tmp_path, f"sys.exit({RUN})\n")
    res = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2, res.stderr
    assert res.stderr == (f"riskmpc evaluate: error: {script} calls riskmpc outside "
                          '`if __name__ == "__main__":` (line 5); the worker processes import '
                          "that script again and would run it again: put the call under that "
                          "guard (or stay in one process: --backend serial, or --workers 1 for "
                          "a report)\n")
    assert not (tmp_path / "run").exists()  # nothing ran


def test_an_unguarded_script_may_run_serially_but_not_report_on_two_processes(tmp_path):
    serial = RUN.replace('"--out"', '"--backend", "serial", "--out"')
    script = _script(tmp_path, f'{serial}\nsys.exit(main(["report", "run", "--workers", "2"]))\n')
    res = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 2, res.stderr
    assert (tmp_path / "run" / "results.jsonl").read_text().count('"status": "ok"') == 1
    assert res.stderr.startswith(f"riskmpc report: error: {script} calls riskmpc outside ")
    assert res.stderr.count("\n") == 1 and "(line 6); the report's worker processes" in res.stderr


def test_a_guarded_script_runs_on_the_process_backend(tmp_path):
    script = _script(tmp_path, f'if __name__ == "__main__":\n    sys.exit({RUN})\n')
    res = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "run" / "results.jsonl").read_text().count('"status": "ok"') == 1


@pytest.mark.parametrize("source, line, guarded", [
    ('if __name__ == "__main__":\n    run()\n', 2, True),
    ('if "__main__" == __name__:\n    run()\n', 2, True),
    ('try:\n    if __name__ == "__main__":\n        run()\nexcept KeyError:\n    pass\n', 3, True),
    ('if __name__ == "__main__":\n    pass\nelse:\n    run()\n', 4, False),
    ('if __name__ != "__main__":\n    run()\n', 2, False),
    ("def go():\n    run()\n\n\ngo()\n", 5, False),
    ("run()\n", 1, False),
    ("this is not python (\n", 1, True),  # unparsable: the check stays out of the way
])
def test_the_main_guard_is_found_where_the_call_is(tmp_path, source, line, guarded):
    path = tmp_path / "s.py"
    path.write_text(source)
    assert main_guard._guarded(str(path), line) is guarded
