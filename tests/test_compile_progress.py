"""Kernel compiles: one stderr line with its time, and kept out of the recorded ``act_time``.

The agent here calls a numba function of its own (not cached), so it compiles at its
first ``act`` in this process, whatever the session's numba cache holds.
"""

from __future__ import annotations

import sys
import uuid

import numpy as np
import pytest

from riskmpc.evaluation import warmup
from riskmpc.evaluation.episode import Task, run_task
from riskmpc.evaluation.presets import EnvSpec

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


@pytest.fixture()
def task(tmp_path, monkeypatch):
    """A task of a fresh agent module whose kernel has never been compiled."""
    module = f"riskmpc_compiling_{uuid.uuid4().hex[:8]}"
    (tmp_path / f"{module}.py").write_text(SOURCE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield Task(agent=f"{module}:Compiling", episode=0, seed=0, max_steps=5, env=EnvSpec())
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



def test_the_printed_table_gives_durations_in_human_units(tmp_path, monkeypatch, capsys):
    from riskmpc.evaluation.cli import main
    from riskmpc.evaluation.report_tables import fmt_seconds

    assert [fmt_seconds(x) for x in (9.363e-05, 0.0123, 1.5, float("nan"))] == [
        "0.0936 ms", "12.3 ms", "1.5 s", "n/a"]
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "--agents", "random", "--episodes", "2", "--backend", "serial",
                 "--no-progress", "--no-figures", "--out", "run"]) == 0
    (row,) = [line for line in capsys.readouterr().out.splitlines()
              if line.startswith("act time median")]
    words = row.split()  # act time median random 2 0.0712 ms 0.0712 ms ...
    assert words[3:5] == ["random", "2"] and words[6] == "ms" and "e-0" not in row
