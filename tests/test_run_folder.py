"""A results folder that was damaged, edited or reused, through the CLI as a user hits it:
invalid and foreign records, damaged trajectories, a linked ``results.jsonl``, resuming
from the run's own config, extending a run, another riskmpc version, absurd sizes and
bad Dask addresses.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from riskmpc.evaluation.cli import main
from riskmpc.evaluation.commands.evaluate import default_out

from .helpers import EVALUATE
from .helpers import TINY_RUN as TINY


def lines(out: Path) -> list[bytes]:
    return (out / "results.jsonl").read_bytes().splitlines(keepends=True)


def resume(*options: str) -> int:
    return main(EVALUATE + ["--out", "run", "--resume", *options])


def test_resume_reads_the_runs_own_config_and_extends_it(run, capsys):
    first = lines(run)
    (run / "results.jsonl").write_bytes(b"".join(first[:1]))
    capsys.readouterr()
    assert resume() == 0  # no preset, no options: the stored config
    assert "2 episode(s) run, 1 already done" in capsys.readouterr().out
    assert len(lines(run)) == 3
    assert resume("--episodes", "5") == 0
    assert "2 episode(s) run, 3 already done" in capsys.readouterr().out
    assert json.loads((run / "config.json").read_text())["episodes"] == 5
    assert resume("tiny.toml", "--episodes", "5") == 0  # the preset agrees but for episodes
    for options, message in ((["--seed", "4"], "--seed contradicts the run in run: it differs in "
                                               "seed (the run's: 0);"),
                             (["--agents", "nominal"], "--agents contradicts"),
                             (["--episodes", "2"], "--episodes 2 is fewer than the 5")):
        assert resume(*options) == 2
        assert message in capsys.readouterr().err


@pytest.mark.parametrize("line, why", [
    (b"{}\n", "agent None is not one of the run's agents"),
    (b"null\n", "not a record (a JSON null)"),
    (b"\0\0\0\0\n", "not valid JSON"),
    ("episode", "episode '5' is not an integer in [0, 3)"),
    ("foreign", "its seeds are not those of episode 0 with root seed 0"),
])
def test_invalid_records_are_named_by_line(run, capsys, line, why):
    if isinstance(line, str):  # a valid record, edited
        rec = json.loads(lines(run)[0])
        if line == "episode":
            rec["episode"] = "5"
        else:
            rec["seeds"]["env"] += 1  # a record of another run
        line = (json.dumps(rec) + "\n").encode()
    (run / "results.jsonl").write_bytes(b"".join(lines(run)[:2]) + line)
    capsys.readouterr()
    assert main(["report", str(run), "--no-figures"]) == 0  # skipped and listed
    err = capsys.readouterr().err
    assert f"line 3 skipped: {why}" in err and "Traceback" not in err
    assert f"line 3 skipped: {why}" in (run / "report.md").read_text()
    assert resume() == 2  # a writer refuses: the file and the line
    assert "run/results.jsonl: line 3 is " in capsys.readouterr().err


def test_damaged_and_missing_trajectories(run, capsys):
    records = [json.loads(line) for line in lines(run)]
    (run / records[0]["trajectory"]).write_bytes(b"PK\x03\x04 not a zip")
    (run / records[1]["trajectory"]).unlink()
    capsys.readouterr()
    assert main(["report", str(run)]) == 0  # the figures leave them out, and say so
    err = capsys.readouterr().err
    assert "random episode 0: left out of the figures" in err and "Traceback" not in err
    assert "random episode 1: left out of the figures" in (run / "report.md").read_text()
    assert resume() == 0  # both run again
    captured = capsys.readouterr()
    assert "2 episode(s) run, 1 already done" in captured.out
    assert "random episode 1: its trajectory does not open" in captured.err
    assert len(lines(run)) == 3
    for rec in map(json.loads, lines(run)):
        assert (run / rec["trajectory"]).stat().st_size > 1000


def test_resume_does_not_follow_a_linked_results_file(run, tmp_path, capsys):
    target = tmp_path / "elsewhere.jsonl"
    shutil.move(run / "results.jsonl", target)
    (run / "results.jsonl").symlink_to(target)
    before = target.read_bytes()
    (run / ".results.jsonl.stale").write_text("x")
    assert resume() == 2
    assert "results.jsonl is a symbolic link" in capsys.readouterr().err
    assert target.read_bytes() == before
    assert main(["report", str(run)]) == 2


def test_resume_cleans_stale_temporaries_and_refuses_another_version(run, capsys):
    stale = [run / ".config.json.abc", run / "trajectories/random/.episode-00001.x.npz"]
    for path in stale:
        path.write_text("left by a kill")
    sessions = json.loads((run / "provenance.json").read_text())
    sessions["sessions"][-1]["versions"]["riskmpc"] = "0.0.1"
    (run / "provenance.json").write_text(json.dumps(sessions))
    assert resume() == 2
    assert "was written by riskmpc 0.0.1" in capsys.readouterr().err
    assert resume("--force") == 0
    assert not any(path.exists() for path in stale)


def test_trajectory_paths_cannot_leave_the_folder(run, tmp_path, capsys):
    rec = json.loads(lines(run)[0])
    rec["trajectory"] = "../../etc/passwd"
    (run / "results.jsonl").write_bytes((json.dumps(rec) + "\n").encode()
                                        + b"".join(lines(run)[1:]))
    assert resume() == 2
    assert "trajectory '../../etc/passwd' is not the store's path" in capsys.readouterr().err
    (run / "results.jsonl").write_bytes(b"".join(lines(run)[1:]))
    outside = tmp_path / "outside"
    shutil.move(run / "trajectories", outside)
    (run / "trajectories").symlink_to(outside)
    assert resume() == 2  # refused before anything is read or written through it
    assert "trajectories leads out of the results folder" in capsys.readouterr().err
    assert len(lines(run)) == 2


@pytest.mark.parametrize("preset, options, message", [
    ("", ["--episodes", "2000000"], "'episodes' must be at most 1000000"),
    ("max_steps = 1000000\n", [], "'max_steps' must be at most 100000"),
    ('[agent.random]\n', [], None),
    ('agents = ["nominal"]\n[agent.nominal]\nn_particles = 200000000\n', [],
     "n_particles must be at most 1000000"),
    ("[env]\nnoise_std = 0\n", [], "env.noise_std must lie in [1e-06, 1.0], got 0.0"),
    ("[env]\nparams = [1e300, 0.5]\n", [], "env.params must stay within (0, 10.0]"),
])
def test_absurd_sizes_are_refused_before_anything_runs(tmp_path, monkeypatch, capsys, preset,
                                                       options, message):
    monkeypatch.chdir(tmp_path)
    body = TINY.replace('agents = ["random"]\n', "") if "agents" in preset else TINY
    if "max_steps" in preset:
        body = body.replace("max_steps = 5\n", "")
    (tmp_path / "p.toml").write_text(body + preset)
    code = main(EVALUATE + ["p.toml", "--out", "out", *options])
    if message is None:  # a control: the same preset with a harmless table runs
        assert code == 0
        return
    assert code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("address, message", [
    ("inproc://x", "is not a Dask scheduler address; give tcp://HOST:PORT"),
    ("tcp://127.0.0.1:9", "cannot reach the Dask scheduler at tcp://127.0.0.1:9 within 1 s"),
])
def test_a_bad_dask_address_is_one_line_and_leaves_no_folder(tmp_path, monkeypatch, capsys,
                                                             address, message):
    pytest.importorskip("distributed")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny.toml").write_text(TINY)
    assert main(["evaluate", "tiny.toml", "--backend", "dask", "--scheduler", address,
                 "--connect-timeout", "1", "--out", "out", "--no-progress"]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_default_folders_do_not_collide_within_a_second():
    names = {default_out("default") for _ in range(50)}
    assert len(names) == 50 and all(n.parent == Path("runs") for n in names)


def test_a_run_killed_before_its_results_file_resumes(run, capsys):
    for name in ("results.jsonl", "report.md", "summary.md"):  # killed between config.json
        (run / name).unlink()                                  # and results.jsonl
    assert main(["report", str(run), "--no-figures"]) == 0
    assert resume() == 0
    assert "3 episode(s) run, 0 already done" in capsys.readouterr().out
