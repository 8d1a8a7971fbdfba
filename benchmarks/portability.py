"""Do the records depend on the CPU's kernels? The same run under other CPUs' code paths.

Runs ``riskmpc evaluate`` (``--preset``, default ``default``; ``--agents``, ``--episodes``
episodes) once as is, then again under each variant that makes a library take another
CPU's code path on this machine:

- ``OPENBLAS_CORETYPE=<core>``: OpenBLAS's kernels for that core (the ones this CPU can
  run: a core whose instructions it lacks fails and is reported as such);
- ``NPY_DISABLE_CPU_FEATURES``: NumPy's SIMD dispatch limited to its baseline (on a CPU
  with AVX-512 this includes NumPy's own exp, log, log10, pow and tanh loops, which round
  otherwise than libm);
- ``GLIBC_TUNABLES=glibc.cpu.hwcaps=-FMA,-AVX2``: the C library's libm without its FMA /
  AVX2 variants (those give other last bits for sin, cos, exp, tanh: as on a CPU without
  FMA).

and compares every episode's record (all metrics but the timings, at full precision) and
its trajectory file (every array but the timings), bit for bit, with the plain run's.

    python benchmarks/portability.py
    python benchmarks/portability.py --agents nominal,sac --episodes 1
    python benchmarks/portability.py --preset outside --agents nominal,cvar --episodes 9
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CORES = ("Prescott", "Nehalem", "Sandybridge", "Haswell", "Zen", "SkylakeX")
#: record fields that are timings (they differ between any two runs)
TIMINGS = {"act_time_max", "act_time_median", "act_time_p95", "solve_time_median",
           "wall_time", "compile_time"}


def variants() -> list[tuple[str, dict[str, str]]]:
    """``(label, environment changes)`` of every variant, the plain run first."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    dispatched = " ".join(f for f in __cpu_dispatch__ if __cpu_features__.get(f))
    out = [("plain", {})]
    out += [(f"OPENBLAS_CORETYPE={core}", {"OPENBLAS_CORETYPE": core}) for core in CORES]
    out.append((f"NPY_DISABLE_CPU_FEATURES={dispatched!r}",
                {"NPY_DISABLE_CPU_FEATURES": dispatched}))
    out.append(("GLIBC_TUNABLES=glibc.cpu.hwcaps=-FMA,-AVX2",
                {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-FMA,-AVX2"}))
    return out


def run(folder: Path, env: dict[str, str], preset: str, agents: str, episodes: int) -> str | None:
    """One ``riskmpc evaluate`` into ``folder``; None, or the last line of its error."""
    command = [sys.executable, "-m", "riskmpc", "evaluate", preset, "--agents", agents,
               "--episodes", str(episodes), "--out", str(folder), "--no-figures",
               "--no-progress", "-q"]
    done = subprocess.run(command, env={**os.environ, **env}, capture_output=True, text=True)
    if done.returncode != 0:
        lines = (done.stderr or done.stdout).strip().splitlines() or [f"exit {done.returncode}"]
        return lines[-1]
    return None


def episodes(folder: Path) -> dict[tuple[str, int], tuple[dict, dict[str, np.ndarray]]]:
    """``(agent, episode) -> (record without timings, trajectory arrays without timings)``."""
    out = {}
    for line in (folder / "results.jsonl").read_text().splitlines():
        record = json.loads(line)
        metrics = {k: v for k, v in record["metrics"].items() if k not in TIMINGS}
        with np.load(folder / record["trajectory"]) as data:
            arrays = {k: data[k] for k in data.files if "time" not in k}
        out[(record["agent"], record["episode"])] = (metrics, arrays)
    return out


def same(a: tuple[dict, dict[str, np.ndarray]], b: tuple[dict, dict[str, np.ndarray]]) -> bool:
    return a[0] == b[0] and a[1].keys() == b[1].keys() and all(
        np.array_equal(a[1][k], b[1][k], equal_nan=True) for k in a[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default="risk-averse,nominal,stochastic,tube,sac")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--preset", default="default",
                        help="a shipped preset or a TOML file (outside: the recovery path)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="riskmpc-portability-") as tmp:
        reference = None
        for n, (label, env) in enumerate(variants()):
            folder = Path(tmp) / f"run-{n}"
            error = run(folder, env, args.preset, args.agents, args.episodes)
            if error is not None:
                print(f"{label}: did not run ({error})")
                continue
            found = episodes(folder)
            if reference is None:
                reference = found
                print(f"{label}: {len(found)} episodes ({args.preset}: {args.agents}, "
                      f"{args.episodes} each)")
                continue
            differ = sorted(key for key in reference if key not in found
                            or not same(reference[key], found[key]))
            by_agent = {agent: sum(1 for a, _ in differ if a == agent)
                        for agent in args.agents.split(",")}
            verdict = "all identical" if not differ else "differ: " + ", ".join(
                f"{agent} {k}/{args.episodes}" for agent, k in by_agent.items() if k)
            print(f"{label}: {len(reference) - len(differ)}/{len(reference)} episodes "
                  f"identical ({verdict})")


if __name__ == "__main__":
    main()
