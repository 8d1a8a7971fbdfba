"""Hostile inputs (issue 27): only agents are called, work is bounded, files are checked
before they take memory, a folder knows what made it, values that cannot run are refused
up front, and the command is recorded before the first episode. Every refusal is one line
on stderr with exit code 2 and nothing of the run lost."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from riskmpc.evaluation.cli import main
from riskmpc.evaluation.config.presets import PresetError, parse_run_config
from riskmpc.evaluation.results.store import ResultsStore, TrajectoryError, lock_folder
from riskmpc.evaluation.run.time_limit import EpisodeTimeout, call_with_limit

from .helpers import npy_bytes

TESTS = Path(__file__).parent
TINY = 'episodes = 2\nmax_steps = 5\nagents = ["random"]\n'


@pytest.fixture()
def folder(tmp_path, monkeypatch):
    """A working directory with tiny.toml and the test agents importable."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(TESTS))
    (tmp_path / "tiny.toml").write_text(TINY)
    return tmp_path


def one_line_error(capsys, command="evaluate"):
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"riskmpc {command}: error: "), err
    assert "Traceback" not in err
    return lines[0]


def evaluate(*args):
    return main(["evaluate", "tiny.toml", "--backend", "serial", "--no-figures", "-q",
                 "--no-progress", *args])


# --- item 4: only agents are called --------------------------------------------------------
@pytest.mark.parametrize("how", ["--agents", "--set", "variant", "sweep"])
def test_os_system_is_refused_and_never_called(folder, monkeypatch, capsys, how):
    calls = []
    monkeypatch.setattr(os, "system", lambda *a, **k: calls.append(a) or 0)
    if how == "--agents":
        code = main(["evaluate", "--agents", "os:system", "--out", "run"])
    elif how == "--set":
        code = main(["evaluate", "--set", 'agents=["os:system"]', "--out", "run"])
    elif how == "variant":
        (folder / "p.toml").write_text('agents = ["x"]\n[agent.x]\nagent = "os:system"\n')
        code = main(["evaluate", "p.toml", "--out", "run"])
    else:
        code = main(["sweep", "--agents", "os:system,nominal", "--values",
                     "env.noise_std=0.01,0.02", "--out", "run"])
    assert code == 2
    line = one_line_error(capsys, "sweep" if how == "sweep" else "evaluate")
    assert "'os:system' is a function, not a class" in line
    assert calls == [] and not (folder / "run").exists()


def test_a_class_without_the_agent_protocol_is_refused(folder, capsys):
    assert main(["evaluate", "--agents", "subprocess:Popen", "--out", "run"]) == 2
    assert "without the agent protocol's method(s) reset, act, diagnostics" in \
        one_line_error(capsys)


# --- item 1: bounded work ------------------------------------------------------------------
@pytest.mark.parametrize("args, message", [
    (["--grid", "env.params.m=0.1:0.4:100000000"],
     "env.params.m: 100000000 values, more than the 1000 a swept key may have (raise the "
     "bound with --max-values N)"),
    (["--values", "env.noise_std=" + ",".join(["0.01"] * 5000)], "5000 values, more than"),
    (["--grid", "env.params.m=0.1:0.4:200", "--grid", "env.params.l=0.3:0.9:200"],
     "the sweep has 200 x 200 = 40000 cells, more than the 10000 allowed (raise the bound "
     "with --max-cells N)"),
    (["--grid", "env.params.m=0.1:0.4:20", "--max-cells", "10"], "20 cells, more than the 10"),
    (["--grid", "env.params.m=0.1:0.4:3", "--max-values", "0"], "--max-values must be >= 1"),
])
def test_sweep_sizes_are_refused_before_planning(folder, capsys, args, message):
    assert main(["sweep", *args, "--out", "s"]) == 2
    assert message in one_line_error(capsys, "sweep")
    assert not (folder / "s").exists()


def test_a_hanging_agent_times_out_alone_on_the_serial_backend(folder, capsys):
    code = evaluate("--agents", "hostile_agents:Sleeper,random", "--episode-timeout", "0.3",
                    "--out", "run")
    assert code == 1
    records = ResultsStore.open(folder / "run").records()
    status = {(r["agent"], r["episode"]): r for r in records}
    assert len(status) == 4
    for e in range(2):
        assert status["random", e]["status"] == "ok"
        assert status["hostile_agents:Sleeper", e]["error"] == \
            "timed out after 0.3 s (--episode-timeout)"


def test_the_time_limit_interrupts_on_the_main_thread_and_on_another():
    import threading
    import time

    with pytest.raises(EpisodeTimeout, match="timed out after 0.2 s"):
        call_with_limit(lambda: time.sleep(60), 0.2)
    assert call_with_limit(lambda: 7, 5.0) == 7
    caught = []
    worker = threading.Thread(target=lambda: _in_a_thread(caught))
    worker.start()
    worker.join(30)
    assert caught == ["timed out after 0.2 s (--episode-timeout)"]


def _in_a_thread(caught):
    import time

    try:
        call_with_limit(lambda: time.sleep(60), 0.2)
    except EpisodeTimeout as exc:
        caught.append(str(exc))


@pytest.mark.parametrize("value", ["0", "-1", "inf", "nan"])
def test_a_bad_episode_timeout_is_exit_2(folder, capsys, value):
    assert evaluate("--episode-timeout", value, "--out", "run") == 2
    assert "--episode-timeout must be a positive number of seconds" in one_line_error(capsys)
    assert not (folder / "run").exists()


def riskmpc(cwd, *args):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (str(TESTS), os.environ.get("PYTHONPATH")) if p))
    return subprocess.run([sys.executable, "-m", "riskmpc.evaluation.cli", *args], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["process", "dask"])
def test_a_hanging_agent_times_out_alone_on_process_and_dask(tmp_path, backend):
    (tmp_path / "tiny.toml").write_text(TINY)
    agents = "hostile_agents:Sleeper,random" + (",hostile_agents:Stubborn"
                                                if backend == "process" else "")
    res = riskmpc(tmp_path, "evaluate", "tiny.toml", "--agents", agents, "--backend", backend,
                  "--workers", "2", "--episode-timeout", "0.5", "--out", "run", "--no-figures")
    assert res.returncode == 1, res.stderr
    status = {(r["agent"], r["episode"]): r for r in ResultsStore.open(tmp_path / "run").records()}
    assert all(status["random", e]["status"] == "ok" for e in range(2))
    for e in range(2):
        assert status["hostile_agents:Sleeper", e]["error"].startswith("timed out after 0.5 s")
        if backend == "process":  # swallows the interrupt: its worker is killed
            assert status["hostile_agents:Stubborn", e]["error"].endswith(
                "it did not stop, so its worker process was killed")


def test_one_step_beyond_its_budget_is_refused_naming_the_keys():
    raw = {"agents": ["risk-averse"], "agent": {"risk-averse": {"horizon": 1000,
                                                               "n_scenarios": 10000}}}
    with pytest.raises(PresetError, match=r"\[agent.risk-averse\]: horizon 1000 x n_scenarios "
                                          r"10000 = 1e\+07 per step, more than the 1e\+05"):
        parse_run_config("t", raw)
    raw["agent"]["risk-averse"] = {"n_particles": 1_000_000, "horizon": 100, "n_scenarios": 20}
    with pytest.raises(PresetError, match="horizon 100 x n_scenarios 20 x n_particles 1000000"):
        parse_run_config("t", raw)
    parse_run_config("t", {"agents": ["risk-averse"]})  # the defaults fit


# --- item 3: files checked before they take memory -----------------------------------------
def _rewrite(path: Path, change) -> None:
    """Rewrite the .npz ``path`` with ``change(members) -> members`` applied."""
    with zipfile.ZipFile(path) as archive:
        members = {n: archive.read(n) for n in archive.namelist()}
    members = change(members)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)


HOSTILE = {
    "a header declaring 10^9 rows": (
        lambda m: {**m, "actions.npy": npy_bytes(np.zeros(5), shape=(10**9,))},
        "actions.npy has shape (1000000000,), not (T,) with T <= max_steps 5"),
    "a stray member": (lambda m: {**m, "payload.bin": b"x"},
                       "members that are no trajectory array: ['payload.bin']"),
    "an integer array": (lambda m: {**m, "stage_costs.npy": npy_bytes(np.zeros(5, dtype=np.int64))},
                         "stage_costs.npy is int64 (5,), not float64 (5,)"),
    "a zip bomb": (lambda m: {**m, "radius.npy": npy_bytes(np.zeros(5)) + bytes(2**24)},
                   "radius.npy declares 16777384 bytes, more than an episode of 5 steps has"),
    "no zip": (None, "BadZipFile"),
    "a flipped byte in the data": ("flip", "Bad CRC-32 for file 'stage_costs.npy'"),
}


def _flip_last_byte(path: Path, member: str) -> None:
    """Flip the last byte of ``member``'s stored data in the .npz ``path`` (its CRC stays)."""
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(member)
    assert info.compress_type == zipfile.ZIP_STORED
    name, extra = struct.unpack("<HH", data[info.header_offset + 26:info.header_offset + 30])
    data[info.header_offset + 30 + name + extra + info.compress_size - 1] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("kind", sorted(HOSTILE))
def test_a_hostile_trajectory_is_one_line_and_report_and_replay_go_on(folder, capsys, kind):
    assert evaluate("--out", "run") == 0
    store = ResultsStore.open(folder / "run")
    record = store.records()[0]
    path = folder / "run" / record["trajectory"]
    change, why = HOSTILE[kind]
    if change is None:
        path.write_bytes(b"not a zip" * 100)
    elif change == "flip":
        _flip_last_byte(path, "stage_costs.npy")
    else:
        _rewrite(path, change)
    with pytest.raises(TrajectoryError, match=why.replace("(", r"\(").replace(")", r"\)")
                       .replace("[", r"\[").replace("]", r"\]")):
        store.trajectory(record)
    capsys.readouterr()
    assert main(["replay", "run", "--agent", "random", "--episode", "0", "--out", "x.gif"]) == 2
    assert path.name in one_line_error(capsys, "replay")
    if kind == "a header declaring 10^9 rows":  # the figures read the trajectories
        assert main(["report", "run"]) == 0
        report = (folder / "run" / "report.md").read_text()
        assert "random episode 0: left out of the figures" in report and path.name in report


DEEP = "[" * 5000 + "]" * 5000


@pytest.mark.parametrize("args, message", [
    (["deep.toml"], "preset 'deep.toml' is nested deeper than 32 levels"),
    (["--set", f"env.params={DEEP}"], "env.params: the value is nested deeper than 32 levels"),
    (["--set", "episodes=3\nseed=4"], "a value is one line; text after it"),
    (["--set", "episodes=3 seed=4"], "is not one TOML value"),
])
def test_nesting_and_text_after_a_value_are_refused(folder, capsys, args, message):
    (folder / "deep.toml").write_text(f"x = {DEEP}\n")
    assert main(["evaluate", *args, "--out", "run"]) == 2
    assert message in one_line_error(capsys)
    assert not (folder / "run").exists()


def test_sweep_values_take_one_value_each(folder, capsys):
    assert main(["sweep", "--values", "env.noise_std=0.01,0.02\n[env]\nx = 1",
                 "--out", "s"]) == 2
    assert "a value is one line" in one_line_error(capsys, "sweep")
    assert main(["sweep", "--values", f"env.params={DEEP}", "--out", "s"]) == 2
    assert "nested deeper than 32 levels" in one_line_error(capsys, "sweep")


def test_deep_json_in_a_folder_is_one_line(folder, capsys):
    assert evaluate("--out", "run") == 0
    results = folder / "run" / "results.jsonl"
    results.write_text(results.read_text() + DEEP + "\n")
    assert main(["report", "run", "--no-figures"]) == 0  # the line is skipped and listed
    assert "nested deeper than 32 levels" in (folder / "run" / "report.md").read_text()
    (folder / "run" / "config.json").write_text(DEEP)
    capsys.readouterr()
    assert main(["report", "run", "--no-figures"]) == 2
    assert "nested deeper than 32 levels" in one_line_error(capsys, "report")


def test_a_huge_bad_value_is_quoted_cut(folder, capsys):
    (folder / "big.toml").write_text('agents = ["risk-averse"]\n[agent.risk-averse]\n'
                                     f'region = "{"a" * 1_000_000}"\n')
    assert main(["evaluate", "big.toml", "--out", "run"]) == 2
    line = one_line_error(capsys)
    assert "region must be one of" in line and "characters cut" in line and len(line) < 3000



@pytest.mark.parametrize("key", ["agent", "episode", "status", "trajectory"])
def test_a_huge_value_in_a_results_line_is_quoted_cut(folder, capsys, key):
    import json

    assert evaluate("--out", "run") == 0
    results = folder / "run" / "results.jsonl"
    record = json.loads(results.read_text().splitlines()[0])
    record[key] = "a" * 1_000_000
    results.write_text(results.read_text() + json.dumps(record) + "\n")
    capsys.readouterr()
    assert main(["report", "run", "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "line 3 skipped" in err and "characters cut" in err and len(err) < 3000
    assert (folder / "run" / "report.md").stat().st_size < 50_000
    assert evaluate("--out", "run", "--resume") == 2
    assert "characters cut" in one_line_error(capsys)

# --- item 2: a folder knows what made it ----------------------------------------------------
def test_evaluate_sweep_and_report_refuse_each_others_folders(folder, capsys):
    assert main(["sweep", "tiny.toml", "--values", "env.noise_std=0.01,0.02", "--episodes", "1",
                 "--reference", "random", "--backend", "serial", "--out", "s", "-q",
                 "--no-figures", "--no-progress"]) == 0
    assert evaluate("--out", "run") == 0
    capsys.readouterr()
    assert evaluate("--out", "s") == 2
    assert "s is a sweep folder made by `riskmpc sweep`" in one_line_error(capsys)
    assert evaluate("--out", "s", "--resume") == 2
    assert "s is a sweep folder" in one_line_error(capsys)
    assert main(["sweep", "tiny.toml", "--values", "env.noise_std=0.01,0.02", "--reference",
                 "random", "--out", "run"]) == 2
    assert "run is a run folder made by `riskmpc evaluate`" in one_line_error(capsys, "sweep")
    (folder / "run" / "sweep.json").write_text("{}")
    assert main(["report", "run"]) == 2
    assert "mixes a run folder" in one_line_error(capsys, "report")


def test_a_second_writer_is_refused_naming_the_first(folder, capsys):
    assert evaluate("--out", "run") == 0
    capsys.readouterr()
    lock = lock_folder(folder / "run")
    try:
        assert evaluate("--out", "run", "--resume", "--episodes", "3") == 2
    finally:
        lock.close()
    assert f"is being written by another process (pid {os.getpid()}:" in one_line_error(capsys)
    assert len(ResultsStore.open(folder / "run").records()) == 2  # nothing lost


# --- item 6: values that cannot run ---------------------------------------------------------
@pytest.mark.parametrize("override, message", [
    ("env.params=[1e-300, 0.5]", "env.params: a pole mass must be >= 1e-06 kg, got 1e-300"),
    ("env.params=[0.2, 1e-300]", "env.params: a pole length must be >= 0.01 m"),
    ("env.noise_std=1e-300", "env.noise_std must lie in [1e-06, 1.0], got 1e-300"),
    ("env.mass_bounds=[1e-300, 0.5]", "env.mass_bounds: a pole mass must be >= 1e-06 kg"),
    ("env.length_bounds=[1e-300, 1.0]", "env.length_bounds: a pole length must be >= 0.01 m"),
    ("env.force_limit=1e300", "env.force_limit must lie in (0, 10000], got 1e+300"),
    ("env.param_schedule=[[1.0, [0.2, 1e-9]]]", "env.param_schedule: a pole length"),
])
def test_values_that_cannot_run_are_refused_naming_the_key(folder, capsys, override, message):
    assert evaluate("--set", override, "--out", "run") == 2
    assert message in one_line_error(capsys)
    assert not (folder / "run").exists()


def test_a_bad_policy_path_is_bad_input(folder, capsys):
    assert evaluate("--agents", "sac", "--set", 'agent.sac.path="nowhere.zip"', "--out",
                    "run") == 2
    assert "agent 'sac': path: no policy file at nowhere.zip" in one_line_error(capsys)
    (folder / "junk.zip").write_bytes(b"junk")
    assert evaluate("--agents", "sac", "--set", 'agent.sac.path="junk.zip"', "--out", "run") == 2
    assert "agent 'sac': path: " in one_line_error(capsys)


def test_a_policy_with_nan_weights_is_refused_when_built(monkeypatch, tmp_path):
    from riskmpc.agents.base import ConfigError
    from riskmpc.agents.rl import agent as sac
    from riskmpc.envs.model import CartPoleModel

    real = sac.read_policy_arrays(sac.shipped_policy_path())
    poisoned = {k: np.full_like(v, np.nan) if v.dtype.kind == "f" else v for k, v in real.items()}
    monkeypatch.setattr(sac, "read_policy_arrays", lambda path: poisoned)
    sac._load_actor.cache_clear()
    path = tmp_path / "nan.zip"
    path.write_bytes(b"stand-in")
    try:
        with pytest.raises(ConfigError, match=r"weights .* are not finite \(NaN or inf\)"):
            sac.SACAgent(CartPoleModel(), path=str(path))
    finally:
        sac._load_actor.cache_clear()


@pytest.mark.parametrize("options, message", [
    ([1, 2], "reset options must be a dict with the keys 'params', 'initial_state', got list"),
    ({"initial_state": "abcd"}, "options['initial_state'] must be 4 finite numbers"),
    ({"initial_state": [0, 0, "a", 0]}, "options['initial_state'] must be 4 finite numbers"),
])
def test_env_reset_options_of_the_wrong_type_name_the_option(options, message):
    import gymnasium as gym

    import riskmpc.envs  # noqa: F401

    env = gym.make("riskmpc/HiddenCartPole-v0")
    with pytest.raises(ValueError) as refused:
        env.reset(options=options)
    assert message in str(refused.value)


# --- item 7: the command is recorded before the first episode --------------------------------
@pytest.mark.parametrize("command", ["evaluate", "sweep"])
def test_command_txt_is_written_before_the_first_episode(folder, monkeypatch, capsys, command):
    from riskmpc.evaluation.run import runner
    from riskmpc.evaluation.studies import sweep

    seen = []

    def stop(*args, **kwargs):  # the first episode would start here: a kill -9 now
        seen.append((folder / "out" / "command.txt").read_text())
        raise KeyboardInterrupt

    monkeypatch.setattr(runner if command == "evaluate" else sweep, "_run", stop)
    args = (["evaluate", "tiny.toml"] if command == "evaluate" else
            ["sweep", "tiny.toml", "--values", "env.noise_std=0.01,0.02", "--reference",
             "random"])
    assert main([*args, "--backend", "serial", "--out", "out"]) == 130
    assert len(seen) == 1 and seen[0].startswith(f"riskmpc {command} tiny.toml")
    assert seen[0].endswith("--out out\n")

