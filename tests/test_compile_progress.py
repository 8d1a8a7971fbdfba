"""Kernel compiles: one stderr line with its time, and kept out of the recorded ``act_time``;
durations in human units in the printed table.

The agent here calls a numba function of its own (not cached), so it compiles at its
first ``act`` in this process, whatever the session's numba cache holds.
"""

from __future__ import annotations

import importlib.util
import sys
import uuid

import numpy as np
import pytest

from riskmpc.evaluation.config.presets import EnvSpec
from riskmpc.evaluation.run import warmup
from riskmpc.evaluation.run.episode import Task, run_task

SOURCE = '''
import numba
from riskmpc.agents.base import BaseAgent

@numba.njit(cache=False)
def _push(q, k):
    out = 0.0
    for i in range(k):
        out += 0.001 * (3.0 - q)
    return out

class Compiling(BaseAgent):
    name = "compiling"

    def _reset(self, observation, seed):
        pass

    def _act(self, observation):
        return _push(observation[2], 10)
'''


def _task(tmp_path, module: str) -> Task:
    """A task of agent ``module:Compiling``, a fresh module whose kernel never compiled."""
    path = tmp_path / f"{module.rpartition('.')[2]}.py"
    path.write_text(SOURCE)
    spec = importlib.util.spec_from_file_location(module, path)
    loaded = importlib.util.module_from_spec(spec)
    sys.modules[module] = loaded
    spec.loader.exec_module(loaded)
    return Task(agent=f"{module}:Compiling", episode=0, seed=0, max_steps=5, env=EnvSpec())


@pytest.fixture()
def task(tmp_path):
    """A task of one of riskmpc's own agent classes (the warm-up runs only those): a module
    put into the ``riskmpc`` namespace for the test."""
    module = f"riskmpc._test_compiling_{uuid.uuid4().hex[:8]}"
    yield _task(tmp_path, module)
    sys.modules.pop(module, None)


@pytest.fixture()
def plugin_task(tmp_path):
    """The same agent in a plug-in's module (outside riskmpc)."""
    module = f"plugin_compiling_{uuid.uuid4().hex[:8]}"
    yield _task(tmp_path, module)
    sys.modules.pop(module, None)


def test_a_compile_in_act_is_recorded_apart_from_act_time(task):
    outcome = run_task(task)
    assert outcome.record["status"] == "ok", outcome.record["error"]
    compile_time = outcome.record["compile_time"]
    assert compile_time > 0  # the first act compiled the kernel
    assert np.max(outcome.trajectory.act_time) < compile_time  # ... and act_time leaves it out
    assert run_task(task).record["compile_time"] == 0.0  # compiled once per process


def test_the_warm_up_says_so_in_one_line_and_the_episode_compiles_nothing(task, capsys):
    warmup.warm_up([task])
    err = capsys.readouterr().err
    assert err.startswith(warmup.NOTICE + " done in ") and err.endswith(" s\n")
    assert err.count("\n") == 1
    assert run_task(task).record["compile_time"] == 0.0
    warmup.warm_up([task])  # nothing left to compile: nothing said
    assert capsys.readouterr().err == ""


def test_a_quiet_warm_up_says_nothing(task, capsys):
    warmup.warm_up([task], quiet=True)
    assert capsys.readouterr().err == ""
    assert run_task(task).record["compile_time"] == 0.0


def test_a_plugin_is_not_warmed_up_its_compile_stays_out_of_act_time(plugin_task, capsys):
    warmup.warm_up([plugin_task])  # a plug-in's code runs only in its episodes
    assert capsys.readouterr().err == ""
    outcome = run_task(plugin_task)
    assert outcome.record["compile_time"] > np.max(outcome.trajectory.act_time)



def test_the_printed_table_gives_durations_in_human_units(tmp_path, monkeypatch, capsys):
    from riskmpc.evaluation.cli import main
    from riskmpc.evaluation.report.tables import fmt_seconds

    assert [fmt_seconds(x) for x in (9.363e-05, 0.0123, 1.5, 1.48e-08, 0.0, float("nan"))] == [
        "0.0936 ms", "12.3 ms", "1.5 s", "0.0148 us", "0 ms", "n/a"]
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "--agents", "random", "--episodes", "2", "--backend", "serial",
                 "--no-progress", "--no-figures", "--out", "run"]) == 0
    (row,) = [line for line in capsys.readouterr().out.splitlines()
              if line.startswith("act time median")]
    words = row.split()  # act time median random 2 0.0712 ms 0.0712 ms ...
    assert words[3:5] == ["random", "2"] and words[6] == "ms" and "e-0" not in row
