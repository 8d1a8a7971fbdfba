"""Studies: agent variants, ``module:Class`` agents, ``[agents-common]``, ``--set`` overrides
and ``riskmpc sweep``, end to end through the command line."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from riskmpc.evaluation.cli import main
from riskmpc.evaluation.config.presets import PresetError, load_run_config, parse_run_config
from riskmpc.evaluation.results.store import ResultsStore

from .helpers import TESTS, assert_identical, comparable

PUSH = '''
import dataclasses
from riskmpc.agents.base import BaseAgent

class Push(BaseAgent):
    """Pushes with a constant force [N]."""
    name = "push"

    @dataclasses.dataclass(frozen=True)
    class Config:
        force: float = 1.0

    def _reset(self, observation, seed):
        pass

    def _act(self, observation):
        return self.config.force
'''
SWING = "test_harness_agents:SwingUpAgent"  # importable through PYTHONPATH


def riskmpc(*args, cwd, timeout=300, **popen):
    """The console script (whose path does not hold the working directory) in ``cwd``,
    with the test agents on PYTHONPATH."""
    script = Path(sys.executable).with_name("riskmpc")
    command = [str(script)] if script.exists() else [sys.executable, "-m",
                                                      "riskmpc.evaluation.cli"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (str(TESTS), os.environ.get("PYTHONPATH")) if p))
    if popen:
        return subprocess.Popen([*command, *args], cwd=cwd, env=env, **popen)
    return subprocess.run([*command, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


# --- variants, module:Class, [agents-common] ----------------------------------------------
def test_variants_and_module_class_agents_end_to_end(tmp_path):
    (tmp_path / "my_agents.py").write_text(PUSH)
    (tmp_path / "study.toml").write_text(
        'episodes = 2\nmax_steps = 10\nagents = ["my_agents:Push", "strong", "random"]\n'
        '[agents-common]\nforce = 2.0\n'
        '[agent.strong]\nagent = "my_agents:Push"\nforce = 3.0\n')
    res = riskmpc("evaluate", "study.toml", "--workers", "2", "--no-figures", "--out", "run",
                  cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    store = ResultsStore.open(tmp_path / "run")
    forces = {(r["agent"], r["episode"]): set(store.trajectory(r).actions.ravel().tolist())
              for r in store.records()}
    assert forces[("my_agents:Push", 0)] == {2.0}  # [agents-common] applies
    assert forces[("strong", 1)] == {3.0}          # its own table overrides it
    configs = json.loads((tmp_path / "run" / "provenance.json").read_text())[
        "sessions"][-1]["agent_configs"]
    assert configs["strong"] == {"agent": "my_agents:Push", "force": 3.0}
    assert configs["my_agents:Push"] == {"force": 2.0}
    report = (tmp_path / "run" / "report.md").read_text()
    assert '- `strong`: `{"agent": "my_agents:Push", "force": 3.0}`' in report


def test_a_module_that_is_not_there_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "--agents", "nowhere:Agent,random", "--out", "run"]) == 2
    err = capsys.readouterr().err
    assert "agent 'nowhere:Agent' (from the working directory or PYTHONPATH) failed to load: " \
           "ModuleNotFoundError: No module named 'nowhere'" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("raw, message", [
    ({"agent": {"nominal": {"agent": "risk-averse"}}},
     r"\[agent.nominal\]: a variant \(agent = 'risk-averse'\) needs a name of its own"),
    ({"agent": {"ra": {"agent": "risk-avers"}}},
     r"agent = 'risk-avers' is not an installed agent; did you mean 'risk-averse'\?"),
    ({"agent": {"a": {"agent": "nominal"}, "b": {"agent": "a"}}},
     r"\[agent.b\]: agent = 'a' is itself a variant; name the agent it configures \('nominal'\)"),
    ({"agent": {"ra": {"agent": "risk-averse", "levl": 0.9}}},
     r"\[agent.ra\]: unknown config key\(s\) \['levl'\] for agent 'risk-averse'"),
    ({"agents-common": {"horizn": 7}}, r"\[agents-common\]: key\(s\) \['horizn'\] fit no "),
    ({"agents": ["nominal", "ghost"], "agent": {"ra": {"agent": "risk-averse"}}},
     r"unknown agent\(s\) \['ghost'\]; installed: .*; variants of this preset: \['ra'\]"),
])
def test_bad_variants_and_common_keys_are_refused(raw, message):
    with pytest.raises(PresetError, match=message):
        parse_run_config("test", {"agents": ["nominal"], **raw})


def test_agents_common_applies_the_keys_each_agent_takes():
    raw = {"agents": ["nominal", "oracle", "random", "ra-99"],
           "agents-common": {"horizon": 7, "n_particles": 200},
           "agent": {"nominal": {"horizon": 9},
                     "ra-99": {"agent": "risk-averse", "coverage": 0.99}}}
    config, warnings = parse_run_config("test", raw)
    assert config.agent_configs["nominal"] == {"horizon": 9, "n_particles": 200}
    assert config.agent_configs["oracle"] == {"horizon": 7}  # no filter: no n_particles
    assert "random" not in config.agent_configs and warnings == []
    assert config.agent_configs["ra-99"] == {"horizon": 7, "n_particles": 200, "coverage": 0.99}
    assert config.variants == {"ra-99": "risk-averse"}
    _, warnings = parse_run_config("test", {"agents": ["random"],
                                            "agents-common": {"horizon": 7}})
    assert warnings == []  # the key fits installed agents that this run does not select
    all_agents, _ = parse_run_config("test", {"agent": {"ra-99": {"agent": "risk-averse"}}})
    assert all_agents.agents[-1] == "ra-99" and "random" in all_agents.agents


# --- --set --------------------------------------------------------------------------------
def test_overrides_change_any_preset_key():
    config, _ = load_run_config("default", overrides=[
        "env.noise_std=0.02", "agent.risk-averse.coverage=0.95", "env.params.m=0.3",
        "agents=[\"nominal\", \"risk-averse\"]", "agent.risk-averse.rule=paper"])
    assert config.env.noise_std == 0.02 and config.env.params == (0.3, 0.5)
    assert config.agent_configs["risk-averse"]["coverage"] == 0.95
    assert config.agent_configs["risk-averse"]["rule"] == "paper"  # a bare word: a string
    assert config.agents == ("nominal", "risk-averse")


@pytest.mark.parametrize("override, message", [
    ("env.nosie_std=0.02", "unknown key(s) ['nosie_std'] in [env]; allowed: "),
    ("env.noise_std=abc", "env.noise_std must be a number >= 0, got 'abc'"),
    ("env.noise_std=[1, 2", "env.noise_std='[1, 2' is not one TOML value"),
    ("episodes=1.5", "'episodes' must be an integer >= 1, got 1.5"),
    ("agent.risk-averse.levl=0.9", "unknown config key(s) ['levl'] for agent 'risk-averse'"),
    ("agent.nominal=3", "an agent key is agent.NAME.KEY"),
    ("env.params.m=0.3", "needs a fixed env.params = [m, l] to change one component"),
    ("env.noise_std", "expected KEY=VALUE"),
])
def test_bad_overrides_exit_2_with_a_message(tmp_path, monkeypatch, capsys, override, message):
    monkeypatch.chdir(tmp_path)
    extra = ["--set", "env.params=prior"] if override.startswith("env.params.") else []
    assert main(["evaluate", *extra, "--set", override]) == 2
    assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # nothing was created


# --- sweep --------------------------------------------------------------------------------
TINY_SWEEP = (f'episodes = 6\nmax_steps = 30\nagents = ["{SWING}", "fast"]\n'
              f'[agent.fast]\nagent = "{SWING}"\ngain = 8.0\n')
SLOW_SWEEP = TINY_SWEEP.replace("gain = 8.0", "gain = 8.0\ndelay = 0.01")  # 0.3 s/episode
SWEEP_ARGS = ("--grid", "env.params.m=0.1:0.4:2", "--values", "env.params.l=0.3,1.5",
              "--reference", SWING)


def test_a_tiny_sweep_writes_the_csv_and_the_maps(tmp_path, monkeypatch, capsys):
    (tmp_path / "tiny.toml").write_text(TINY_SWEEP)
    # serial: the backends are compared on sweeps by the slow tests below
    res = riskmpc("sweep", "tiny.toml", *SWEEP_ARGS, "--backend", "serial", "--out", "sw",
                  cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    sw = tmp_path / "sw"
    rows = list(csv.DictReader((sw / "sweep.csv").open()))
    cells = {r["cell"] for r in rows}
    assert len(cells) == 4 and {r["in_prior"] for r in rows if r["env.params.l"] == "1.5"} == {
        "False"} and {r["in_prior"] for r in rows if r["env.params.l"] == "0.3"} == {"True"}
    diffs = [r for r in rows if r["row"] == "difference"]
    assert len(diffs) == 12 and {r["agent"] for r in diffs} == {"fast"}
    assert {r["metric"] for r in diffs} == {"total_cost", "safe", "success"}
    assert all(r["n"] == "6" for r in diffs)
    assert all(r["p_holm"] for r in diffs if float(r["mean"]) != 0)  # not run: all equal
    # 6 paired episodes: underpowered exactly when fewer than 6 of them differ
    assert all(r["underpowered"] == str(int(r["nonzero"]) < 6) for r in diffs)
    assert {r["underpowered"] for r in diffs if r["metric"] == "safe"} == {"True"}  # no track
    cost = [r for r in rows if r["row"] == "mean" and r["metric"] == "total_cost"]
    assert all(float(r["ci_low"]) <= float(r["mean"]) <= float(r["ci_high"]) for r in cost)
    assert sorted(p.name for p in (sw / "heatmaps").iterdir()) == [
        *(f"fast-minus-test_harness_agents_SwingUpAgent_{m}.png" for m in ("safe", "success",
                                                                          "total_cost")),
        "fast.png", "test_harness_agents_SwingUpAgent.png"]
    index = json.loads((sw / "sweep.json").read_text())
    stores = [ResultsStore.open(sw / "cells" / c["name"]) for c in index["cells"]]
    seeds = [[r["seeds"] for r in s.records()] for s in stores]
    assert all(s == seeds[0] for s in seeds)  # common random numbers across cells
    assert [r["theta_true"] for r in stores[1].records()][0] == [0.1, 1.5]
    # in this process from here on: a cell is an ordinary run (`riskmpc evaluate` of its
    # config gives the same records); report rebuilds; a finished sweep resumes to nothing;
    # another grid is refused
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(TESTS))
    assert main(["evaluate", "tiny.toml", "--set", "env.params=[0.1, 1.5]", "--backend",
                 "serial", "--no-figures", "--no-progress", "--out", "one"]) == 0
    assert_identical(comparable(ResultsStore.open(tmp_path / "one")), comparable(stores[1]))
    # the report rebuilt by two processes (the cells' rows, the figures) is the serial
    # sweep's, byte for byte
    made = {p.relative_to(sw): p.read_bytes()
            for p in [sw / "sweep.csv", sw / "sweep.md", *(sw / "heatmaps").iterdir()]}
    (sw / "sweep.csv").unlink()
    assert main(["report", "sw", "--workers", "2"]) == 0
    assert {p: (sw / p).read_bytes() for p in made} == made
    assert main(["report", "sw", "--workers", "0"]) == 2
    assert "--workers must be >= 1, got 0" in capsys.readouterr().err
    capsys.readouterr()
    assert main(["sweep", "tiny.toml", *SWEEP_ARGS, "--out", "sw", "--resume", "--backend",
                 "serial", "--no-figures"]) == 0
    assert "0 episode(s) run, 48 already done" in capsys.readouterr().out
    assert main(["sweep", "tiny.toml", "--grid", "env.params.m=0.1:0.4:3", "--values",
                 "env.params.l=0.3,1.5", "--reference", SWING, "--out", "sw", "--resume"]) == 2
    assert "holds another sweep (differs in ['axes', 'cells'])" in capsys.readouterr().err


@pytest.mark.parametrize("args, message", [
    ([], "give the keys to sweep"),
    (["--grid", "env.params.m=0.1:0.4"], "expected KEY=LO:HI:N"),
    (["--grid", "env.params.m=-0.1:0.4:2"], "sweep cell env.params.m=-0.1: env.params must "
                                            "be positive"),
    (["--values", "agent.tube.credible_level=0.8,0.9", "--agents", "nominal"],
     "run the same config: the swept key changes nothing for the selected agents"),
    (["--values", "env.noise_std=0.01,0.02", "--reference", "oracle", "--agents", "nominal"],
     "--reference 'oracle' is not an agent of the sweep"),
])
def test_bad_sweeps_exit_2_with_a_message(tmp_path, monkeypatch, capsys, args, message):
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", *args]) == 2
    assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def _wait_for_records(folder: Path, count: int, process: subprocess.Popen) -> None:
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and process.poll() is None:
        lines = sum(p.read_text().count("\n") for p in folder.glob("cells/*/results.jsonl"))
        if lines >= count:
            return
        time.sleep(0.2)
    raise AssertionError(f"fewer than {count} records in {folder} in time")


def _serial_reference(tmp_path: Path) -> dict:
    res = riskmpc("sweep", "tiny.toml", *SWEEP_ARGS, "--backend", "serial", "--no-figures",
                  "--out", "serial", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    return _sweep_records(tmp_path / "serial")


def _sweep_records(folder: Path) -> dict:
    return {c.name: comparable(ResultsStore.open(c)) for c in (folder / "cells").iterdir()}


def _assert_same_sweep(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for cell in a:
        assert_identical(a[cell], b[cell])


@pytest.mark.slow
def test_sweep_resume_after_a_kill_equals_an_uninterrupted_sweep(tmp_path):
    (tmp_path / "tiny.toml").write_text(SLOW_SWEEP)
    reference = _serial_reference(tmp_path)
    run = riskmpc("sweep", "tiny.toml", *SWEEP_ARGS, "--workers", "2", "--no-progress",
                  "--out", "sw", cwd=tmp_path, stdout=subprocess.DEVNULL,
                  stderr=subprocess.DEVNULL)
    _wait_for_records(tmp_path / "sw", 16, run)
    run.send_signal(signal.SIGKILL)
    run.wait(30)
    before = sum(len(ResultsStore.open(c).records()) for c in (tmp_path / "sw/cells").iterdir())
    assert 16 <= before < 48
    res = riskmpc("sweep", "tiny.toml", *SWEEP_ARGS, "--workers", "2", "--no-figures",
                  "--out", "sw", "--resume", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert f"{48 - before} episode(s) run, {before} already done" in res.stdout  # none twice
    _assert_same_sweep(reference, _sweep_records(tmp_path / "sw"))


@pytest.mark.slow
def test_sweep_on_a_dask_cluster_survives_a_worker_kill(tmp_path):
    """``dask scheduler`` and two ``dask worker`` processes; one worker is killed in the
    middle of the sweep and started again; the sweep equals a serial one, bit for bit."""
    pytest.importorskip("dask.distributed")
    dask = Path(sys.executable).with_name("dask")
    if not dask.exists():
        pytest.skip("the dask command is not installed next to this python")
    (tmp_path / "tiny.toml").write_text(SLOW_SWEEP)
    reference = _serial_reference(tmp_path)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (str(TESTS), os.environ.get("PYTHONPATH")) if p))
    file = tmp_path / "scheduler.json"
    quiet = {"cwd": tmp_path, "env": env, "stdout": subprocess.DEVNULL,
             "stderr": subprocess.DEVNULL}
    scheduler = subprocess.Popen([str(dask), "scheduler", "--port", "0", "--no-dashboard",
                                  "--scheduler-file", str(file)], **quiet)

    def worker() -> subprocess.Popen:
        return subprocess.Popen([str(dask), "worker", "--scheduler-file", str(file),
                                 "--nthreads", "1", "--no-nanny", "--no-dashboard"],
                                **quiet)

    processes = [scheduler]
    try:
        deadline = time.monotonic() + 60
        while not file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(file.read_text())["address"]
        processes += [worker(), worker()]
        run = riskmpc("sweep", "tiny.toml", *SWEEP_ARGS, "--backend", "dask", "--scheduler",
                      address, "--no-progress", "--no-figures", "--out", "sw", cwd=tmp_path,
                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        processes.append(run)
        _wait_for_records(tmp_path / "sw", 12, run)
        processes[1].kill()  # SIGKILL: the worker itself (no nanny restarts it)
        processes[1].wait(30)
        processes.append(worker())  # started again
        out, err = run.communicate(timeout=300)
        assert run.returncode == 0, err
        assert "48 episode(s) run, 0 already done" in out
    finally:
        for p in reversed(processes):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
    _assert_same_sweep(reference, _sweep_records(tmp_path / "sw"))


def test_report_of_a_sweep_without_its_cells_keeps_the_csv(tmp_path, capsys):
    """A committed sweep (csv and maps, no cells): `riskmpc report` refuses, overwrites nothing."""
    (tmp_path / "sweep.json").write_text(json.dumps({
        "preset": "default", "reference": "nominal",
        "axes": [{"key": "env.noise_std", "values": [0.01]}],
        "cells": [{"name": "000_noise_std=0.01", "values": {"env.noise_std": 0.01},
                   "in_prior": True}]}))
    (tmp_path / "sweep.csv").write_text("the committed numbers\n")
    assert main(["report", str(tmp_path)]) == 2
    assert "nothing to rebuild" in capsys.readouterr().err
    assert (tmp_path / "sweep.csv").read_text() == "the committed numbers\n"


def test_difference_map_labels_mark_underpowered_and_significant_cells():
    """A cell whose pairs differ in fewer than 6 episodes is labelled underpowered and
    counted (the map's caption says how many); a significant one carries a star."""
    from riskmpc.evaluation.studies.rows import Row
    from riskmpc.evaluation.studies.sweep_plots import difference_labels

    base = dict(cell="c", values={}, in_prior=True, kind="difference", agent="a",
                metric="safe", n=50, ci_low=0.0, ci_high=0.0)
    found = {(0, 0): Row(**base, mean=0.04, nonzero=2, p=0.5, p_holm=0.9),
             (0, 1): Row(**base, mean=0.26, nonzero=17, p=0.001, p_holm=0.002),
             (1, 0): Row(**base, mean=0.0, nonzero=6, p=1.0, p_holm=1.0)}
    shown = np.array([[0.04, 0.26], [0.0, np.nan]])
    texts, weak = difference_labels(shown, found, fraction=True)
    assert weak == 1
    assert texts[0, 0] == "+0.04\nunderpowered" and texts[0, 1] == "+0.26*"
    assert texts[1, 0] == "+0.00" and texts[1, 1] == ""
    texts, _ = difference_labels(shown * 100, found, fraction=False)
    assert texts[0, 1] == "+26.0%*"
