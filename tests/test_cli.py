"""The ``riskmpc`` command line end to end on tiny runs: as a subprocess (the console
script, ``python -m riskmpc``) and through :func:`~riskmpc.evaluation.cli.main` here."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from riskmpc.evaluation.cli import main

from .helpers import TEST_AGENTS, TESTS, install_distribution

pytestmark = pytest.mark.toy_agents  # its runs use toy agents only (conftest.py)

TINY = 'episodes = 2\nmax_steps = 20\nagents = ["random"]\n'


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


def test_evaluate_then_report_end_to_end(tmp_path, monkeypatch, capsys):
    # in this process; the command as a subprocess: the console script and python -m
    # riskmpc tests here, test_crash, test_plugins, test_studies, test_reproducibility
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny.toml").write_text(TINY)
    assert main(["evaluate", "tiny.toml", "--backend", "serial", "--no-figures"]) == 0
    out, err = capsys.readouterr()
    runs = list((tmp_path / "runs").iterdir())
    assert len(runs) == 1 and runs[0].name.startswith("tiny-")  # default --out
    assert f"results and report in {Path('runs') / runs[0].name}/" in out
    assert "total cost" in out and "episodes: 2/2 ep (100%)" in err  # table, progress
    records = [json.loads(line) for line in (runs[0] / "results.jsonl").read_text().splitlines()]
    assert [(r["agent"], r["episode"], r["steps"]) for r in records] == [("random", 0, 20),
                                                                        ("random", 1, 20)]
    (runs[0] / "summary.md").unlink()
    assert main(["report", str(runs[0]), "--no-figures"]) == 0
    assert "total cost" in capsys.readouterr().out
    assert (runs[0] / "summary.md").is_file()
    # a folder kept without its results (docs/ keeps only the reports): refused, its
    # report left as it is
    kept = tmp_path / "kept"
    kept.mkdir()
    for name in ("config.json", "summary.md"):
        (kept / name).write_bytes((runs[0] / name).read_bytes())
    assert main(["report", str(kept)]) == 2
    assert f"{kept} holds no results.jsonl: no episode to report" in capsys.readouterr().err
    assert (kept / "summary.md").read_bytes() == (runs[0] / "summary.md").read_bytes()
    # resume of a finished run runs nothing; a larger --episodes extends it
    assert main(["evaluate", "tiny.toml", "--out", str(runs[0]), "--resume", "--no-figures"]) == 0
    assert "0 episode(s) run, 2 already done" in capsys.readouterr().out
    assert main(["evaluate", "--out", str(runs[0]), "--resume", "--episodes", "3",
                 "--no-figures"]) == 0
    assert "1 episode(s) run, 2 already done" in capsys.readouterr().out
    assert json.loads((runs[0] / "config.json").read_text())["episodes"] == 3


@pytest.mark.parametrize("args, message", [
    (["evaluate", "nopreset"], "unknown preset 'nopreset'; give one of "
                               "['default', 'outside', 'paper', 'payload', 'safe', 'track']"),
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


def test_failed_episodes_exit_1(tmp_path, monkeypatch, capsys):
    """In this process, on 2 worker processes, with the failing agent as a plug-in."""
    monkeypatch.syspath_prepend(str(TESTS))  # the failing agent's module, as a user's plug-in
    install_distribution(tmp_path, "cli-test-agents", {"failing": TEST_AGENTS["failing"]})
    monkeypatch.syspath_prepend(str(tmp_path))  # the plug-in, here and in the workers
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny.toml").write_text(TINY.replace('["random"]', '["random", "failing"]'))
    assert main(["evaluate", "tiny.toml", "--out", "run", "--workers", "2",
                 "--no-figures"]) == 1
    out, err = capsys.readouterr()
    assert "failing episode 0 failed: RuntimeError: boom at step 5" in err or \
        "failing episode 1 failed: RuntimeError: boom at step 5" in err
    assert "2 episode(s) failed" in err and "random" in out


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
