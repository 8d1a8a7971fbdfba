"""``riskmpc bench`` end to end on a tiny budget, and the step-time statistics."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from riskmpc.evaluation.cli import main
from riskmpc.evaluation.run.bench import step_stats


@pytest.mark.slow  # long: runs in CI's slow pass (pytest -m slow)
def test_bench_writes_positive_finite_figures(tmp_path):
    out = tmp_path / "bench.json"
    res = subprocess.run([sys.executable, "-m", "riskmpc.evaluation.cli", "bench", "--episodes",
                          "1", "--agents", "random,nominal,not-installed", "--presets",
                          "default,paper", "--max-steps", "10", "--env-steps", "200",
                          "--env-repeats", "2", "--json", str(out)],
                         capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr
    data = json.loads(out.read_text())
    assert set(data["agents"]) == {"default", "paper"}
    assert data["skipped"] == ["not-installed"] and "skipped" in res.stdout
    for preset, agents in data["agents"].items():
        assert set(agents) == {"random", "nominal"}, preset
        for stats in agents.values():
            assert stats["steps"] == 10
            values = [v for k, v in stats.items() if k != "steps"]
            assert all(math.isfinite(v) and v > 0 for v in values), stats
            assert (stats["wall_ms_median"] <= stats["wall_ms_p95"] <= stats["wall_ms_p99"]
                    <= stats["wall_ms_max"])
    assert set(data["env"]) == {"gym.make", "unwrapped"}
    for row in data["env"].values():
        assert all(math.isfinite(v) and v > 0 for v in row.values())
        assert row["ratio"] == pytest.approx(row["riskmpc_steps_per_s"]
                                             / row["cartpole_v1_steps_per_s"])
    assert len(data["machine"]["load_average"]) == 3


def test_step_stats_of_known_times():
    wall = np.array([1.0, 2.0, 3.0, 4.0, 10.0]) * 1e-3  # [s]
    stats = step_stats(wall, dt=0.03, cpu=wall / 2)
    assert stats["wall_ms_median"] == pytest.approx(3.0)
    assert stats["wall_ms_max"] == pytest.approx(10.0)
    assert stats["cpu_ms_median"] == pytest.approx(1.5)
    assert stats["real_time_factor"] == pytest.approx(10.0)
    assert stats["steps"] == 5


@pytest.mark.parametrize("args", [["--episodes", "0"], ["--presets", "no-such-preset"]])
def test_bench_rejects_bad_input(args, capsys):
    assert main(["bench", "--no-env", *args]) == 2
    assert "riskmpc bench: error" in capsys.readouterr().err
