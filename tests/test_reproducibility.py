"""Same seed, same numbers: every shipped agent gives bit-identical episodes whether
numba's kernels are compiled afresh (an empty ``NUMBA_CACHE_DIR``) or loaded from the disk
cache, and on the serial backend and the process backend (a fresh ``riskmpc evaluate``
whose fork server preloads the run's agents); and a recovery from a truth outside the
prior is the same whether NumPy's AVX-512 loops are on or off.

The kernels are compiled with strict IEEE arithmetic (:mod:`riskmpc.jit`); with
fast-math the cold and warm runs of this test differed (tube episode 0: 8037 vs 3383).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numpy.lib.introspect import opt_func_info

TIMING = ("act_time", "solve_time", "step_time", "wall_time")
AGENTS = "risk-averse,tube,nominal,stochastic,cvar,oracle,sac,random"  # all shipped but the IPOPT peer


def _evaluate(out: Path, cache: Path, *extra: str) -> None:
    """The default preset's agents and settings, 2 episodes of 40 steps (swing-up and catch)."""
    preset = out.parent / "short.toml"
    preset.write_text("max_steps = 40\n[env]\nparams = [0.2, 0.5]\n")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    res = subprocess.run([sys.executable, "-m", "riskmpc.evaluation.cli", "evaluate", str(preset),
                          "--agents", AGENTS, "--episodes", "2", "--no-figures",
                          "--no-progress", "--out", str(out), *extra],
                         env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]


def _untimed(run: Path) -> dict[tuple[str, int], tuple[dict, dict[str, np.ndarray]]]:
    """Every record and trajectory of a run folder, without its timing fields."""
    out = {}
    for line in (run / "results.jsonl").read_text().splitlines():
        rec = json.loads(line)
        rec["metrics"] = {k: v for k, v in rec["metrics"].items() if not k.startswith(TIMING)}
        rec.pop("wall_time")
        with np.load(run / rec["trajectory"]) as npz:
            arrays = {k: npz[k] for k in npz.files if not k.startswith(TIMING)}
        out[rec["agent"], rec["episode"]] = (rec, arrays)
    return out


def _assert_identical(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert a[key][0] == b[key][0], key  # floats compared exactly
        assert a[key][1].keys() == b[key][1].keys()
        for name, arr in a[key][1].items():
            assert np.array_equal(arr, b[key][1][name], equal_nan=True), (key, name)


def _cold(tmp_path: Path) -> tuple[Path, dict]:
    """A serial run that compiles every kernel into an empty cache: ``(cache, its episodes)``."""
    cache = tmp_path / "numba-cache"  # empty: the first run compiles every kernel
    cache.mkdir()
    _evaluate(tmp_path / "cold", cache, "--backend", "serial")
    assert any(cache.rglob("*.nbi")), "the run left no numba cache: the warm run would not be warm"
    cold = _untimed(tmp_path / "cold")
    assert len(cold) == 16 and all(rec["status"] == "ok" for rec, _ in cold.values())
    return cache, cold


@pytest.mark.slow  # two cold compiles beside the session's: the default suite's longest test
@pytest.mark.own_numba_cache  # its runs compile into a cache of their own
def test_cold_cache_and_warm_cache_are_bit_identical(tmp_path):
    cache, cold = _cold(tmp_path)
    _evaluate(tmp_path / "warm", cache, "--backend", "serial")   # loads them from the cache
    _assert_identical(cold, _untimed(tmp_path / "warm"))


@pytest.mark.slow  # the default suite compares the backends on the test agents (test_harness)
@pytest.mark.own_numba_cache
def test_a_cold_serial_run_and_a_warm_process_run_are_bit_identical(tmp_path):
    cache, cold = _cold(tmp_path)
    _evaluate(tmp_path / "process", cache, "--backend", "process", "--workers", "2")
    _assert_identical(cold, _untimed(tmp_path / "process"))


# a truth outside the prior under random forces (tests/test_task_settings.py's random_forcing
# at (0.6, 0.2), seed 0, 20 steps), then a recovery's fit and box
_RECOVERY = """
import gymnasium as gym, numpy as np
import riskmpc.envs
from riskmpc.agents.estimation import MisspecificationTest
env = gym.make(riskmpc.envs.ENV_ID, disable_env_checker=True, params=(0.6, 0.2))
obs, _ = env.reset(seed=0)
rng = np.random.default_rng(0)
test = MisspecificationTest(env.unwrapped.model, alpha=0.01)
for _ in range(20):
    u = float(np.float32(rng.uniform(-10, 10)))
    nxt = env.step([u])[0]
    test.add(obs, u, nxt)
    obs = nxt
low, high = env.unwrapped.model.prior_low / 10, env.unwrapped.model.prior_high * 10
box = test.consistent_box(low, high)
print([float(v).hex() for v in (*test.fit(low, high)[0], *box[0], *box[1])])
"""


#: whether NumPy runs its AVX-512 loop for float64 power on this machine
_NUMPY_AVX512 = any(v["current"] == "X86_V4" for v in opt_func_info(
    func_name="power", signature="float64")["power"].values())


@pytest.mark.skipif(not _NUMPY_AVX512,
                    reason="NumPy runs no AVX-512 loop for float64 power here: it calls libm")
def test_a_recovery_s_fit_and_box_do_not_move_with_numpy_s_simd_code():
    """With AVX-512 NumPy computes log10 and pow with SIMD code of its own, which rounds
    differently from libm (the committed outside-the-prior runs did not reproduce on such
    a CPU); the recovery's grid uses libm's scalar functions, so the fit and the box are
    the same bits whether NumPy's AVX-512 loops are on or off."""
    outputs = []
    for extra in ({}, {"NPY_DISABLE_CPU_FEATURES": "X86_V4"}):
        res = subprocess.run([sys.executable, "-c", _RECOVERY], capture_output=True, text=True,
                             env={**os.environ, **extra}, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        outputs.append(res.stdout.strip().splitlines()[-1])
    assert outputs[0] == outputs[1]
