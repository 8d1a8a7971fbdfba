"""The ``riskmpc`` command line end to end, in subprocesses, on tiny runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from riskmpc.evaluation.cli import main

TINY = 'episodes = 2\nmax_steps = 20\nagents = ["random"]\n'


def riskmpc(*args, cwd=None, env=None):
    return subprocess.run([sys.executable, "-m", "riskmpc.evaluation.cli", *args], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("command", [[], ["evaluate"], ["report"], ["agents"]])
def test_help_everywhere(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([*command, "--help"])
    assert exit_.value.code == 0 and "usage: riskmpc" in capsys.readouterr().out


def test_the_console_script_runs():
    script = Path(sys.executable).with_name("riskmpc")
    if not script.exists():
        pytest.skip("the riskmpc console script is not installed next to this python")
    res = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "evaluate" in res.stdout and "report" in res.stdout


def test_evaluate_then_report_end_to_end(tmp_path):
    (tmp_path / "tiny.toml").write_text(TINY)
    res = riskmpc("evaluate", "tiny.toml", "--backend", "serial", "--no-figures", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    runs = list((tmp_path / "runs").iterdir())
    assert len(runs) == 1 and runs[0].name.startswith("tiny-")  # default --out
    assert f"results and report in {Path('runs') / runs[0].name}/" in res.stdout
    assert "total cost" in res.stdout and "episodes: 2/2 ep (100%)" in res.stderr  # table, progress
    records = [json.loads(line) for line in (runs[0] / "results.jsonl").read_text().splitlines()]
    assert [(r["agent"], r["episode"], r["steps"]) for r in records] == [("random", 0, 20),
                                                                        ("random", 1, 20)]
    (runs[0] / "summary.md").unlink()
    res = riskmpc("report", str(runs[0]), "--no-figures")
    assert res.returncode == 0 and "total cost" in res.stdout
    assert (runs[0] / "summary.md").is_file()
    # resume of a finished run runs nothing; a larger --episodes extends it
    res = riskmpc("evaluate", "tiny.toml", "--out", str(runs[0]), "--resume", "--no-figures",
                  cwd=tmp_path)
    assert res.returncode == 0 and "0 episode(s) run, 2 already done" in res.stdout
    res = riskmpc("evaluate", "--out", str(runs[0]), "--resume", "--episodes", "3",
                  "--no-figures", cwd=tmp_path)
    assert res.returncode == 0 and "1 episode(s) run, 2 already done" in res.stdout
    assert json.loads((runs[0] / "config.json").read_text())["episodes"] == 3


@pytest.mark.parametrize("args, message", [
    (["evaluate", "nopreset"], "unknown preset 'nopreset'; give one of ['default', 'outside', 'paper', 'payload', 'track']"),
    (["evaluate", "--agents", "random,ghost"], "unknown agent(s) ['ghost']; installed: "),
    (["evaluate", "--episodes", "0"], "'episodes' must be an integer >= 1"),
    (["evaluate", "--resume"], "--resume needs --out DIR"),
    (["evaluate", "--backend", "serial", "--scheduler", "tcp://127.0.0.1:1", "--out", "x"],
     "--scheduler needs --backend dask"),
    (["report", "nowhere"], "is not a riskmpc results folder"),
])
def test_bad_input_exits_2_with_a_message(tmp_path, monkeypatch, capsys, args, message):
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # nothing was created


def test_unknown_option_is_a_usage_error(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(["evaluate", "--episode", "3"])  # no abbreviations
    assert exit_.value.code == 2 and "unrecognized arguments" in capsys.readouterr().err


def test_failed_episodes_exit_1(tmp_path):
    tests = Path(__file__).parent
    sys.path.insert(0, str(tests))
    try:
        import test_harness_agents as helper
    finally:
        sys.path.remove(str(tests))
    helper.install_distribution(tmp_path, "cli-test-agents",
                                {"failing": helper.TEST_AGENTS["failing"]})
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(tests)]))
    (tmp_path / "tiny.toml").write_text(TINY.replace('["random"]', '["random", "failing"]'))
    res = riskmpc("evaluate", "tiny.toml", "--out", "run", "--workers", "2", "--no-figures",
                  cwd=tmp_path, env=env)
    assert res.returncode == 1
    assert "failing episode 0 failed: RuntimeError: boom at step 5" in res.stderr or \
        "failing episode 1 failed: RuntimeError: boom at step 5" in res.stderr
    assert "2 episode(s) failed" in res.stderr and "random" in res.stdout


def test_progress_in_a_log_is_a_line_per_tenth_and_quiet_hides_it(tmp_path, capsys):
    from riskmpc.evaluation.cli import main

    preset = tmp_path / "short.toml"
    preset.write_text("max_steps = 5\n[env]\nparams = [0.2, 0.5]\n")
    common = [str(preset), "--agents", "random", "--episodes", "20", "--backend", "serial",
              "--no-figures"]
    assert main(["evaluate", *common, "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err  # stderr is not a terminal here: no bar redrawn
    lines = [line for line in err.splitlines() if line.startswith("episodes:")]
    assert "\r" not in err and len(lines) == 10 and lines[-1].startswith("episodes: 20/20 ep (100%)")
    assert main(["evaluate", *common, "--out", str(tmp_path / "b"), "-q"]) == 0
    assert "episodes:" not in capsys.readouterr().err
    assert main(["-v", "evaluate", *common, "--out", str(tmp_path / "c")]) == 0
    assert capsys.readouterr().err.count("episodes:") == 30  # debug: one per episode too


def test_python_dash_m_riskmpc_and_the_version():
    import subprocess
    import sys

    import riskmpc

    res = subprocess.run([sys.executable, "-m", "riskmpc", "--version"], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.strip() == f"riskmpc {riskmpc.__version__}"
    from importlib import metadata, resources

    assert riskmpc.__version__ == metadata.version("riskmpc")
    assert resources.files("riskmpc").joinpath("py.typed").is_file()
