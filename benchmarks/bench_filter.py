"""Speed of one particle-filter update (propagate, weight, resample, credible region).

For each cloud size N, runs the filter and the forward-shrinking ambiguity set (ETI,
level 0.9) over a recorded 60-step trajectory of the env under random forces, and prints
the median time of one full step (``ParticleFilter.update`` + ``AmbiguitySet.update``) in
wall-clock and in this thread's CPU time (less disturbed when other jobs share the
cores), its parts, an HPD region for comparison, and — as a baseline measured in the same run —
one evaluation of the NumPy reference dynamics ``model.step`` for the N particles.
Timings are medians over all steps of all repeats; the machine may be shared, so compare
the ratios of one run rather than absolute figures across runs.

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 python benchmarks/bench_filter.py
    python benchmarks/bench_filter.py --sizes 100 1000 --repeats 5 --no-plot

Writes ``bench_filter.json`` and ``bench_filter.png`` (growth curve) next to this file.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import riskmpc.envs  # noqa: F401  (registers the environment)
from riskmpc.agents.estimation import AmbiguitySet, ParticleFilter, credible_region
from riskmpc.evaluation.run.rollout import PolicyAgent, Transitions, run_episode

HERE = Path(__file__).resolve().parent
SIZES = (100, 300, 1000, 3000, 10_000, 30_000, 100_000)


def record(steps: int, seed: int = 0):
    """The model and ``steps`` transitions ``(x, u, x_next)`` under u uniform in [-5, 5] N."""
    env = gym.make("riskmpc/HiddenCartPole-v0", max_episode_steps=steps)
    x, _ = env.reset(seed=seed, options={"params": (0.2, 0.5)})
    forces = iter(np.random.default_rng(seed).uniform(-5.0, 5.0, steps))
    transitions = Transitions()
    run_episode(env, PolicyAgent(lambda _: np.array([next(forces)])), x, seed=seed,
                observers=[transitions])
    return env.unwrapped.model, transitions.steps


def median_us(samples: list[float]) -> float:
    return float(np.median(samples) * 1e6)


def bench_size(model, transitions, n: int, repeats: int) -> dict[str, float]:
    full, cpu, filt, region, hpd, numpy_step = [], [], [], [], [], []
    support = (model.prior_low, model.prior_high)
    for rep in range(repeats + 1):  # repeat 0 warms up (numba compilation, caches)
        pf = ParticleFilter(model, n, rng=np.random.default_rng(rep))
        amb = AmbiguitySet(0.9, "eti")
        for x_prev, u, x in transitions:
            c0 = time.thread_time()
            t0 = time.perf_counter()
            pf.update(x_prev, u, x)
            t1 = time.perf_counter()
            amb.update(pf.particles, pf.weights)
            t2 = time.perf_counter()
            c2 = time.thread_time()
            credible_region(pf.particles, pf.weights, 0.9, "hpd", support=support)
            t3 = time.perf_counter()
            model.step(x_prev, u, pf.particles)
            t4 = time.perf_counter()
            if rep:
                full.append(t2 - t0)
                cpu.append(c2 - c0)
                filt.append(t1 - t0)
                region.append(t2 - t1)
                hpd.append(t3 - t2)
                numpy_step.append(t4 - t3)
    return {"n": n, "full_us": median_us(full), "full_cpu_us": median_us(cpu),
            "filter_us": median_us(filt),
            "eti_region_us": median_us(region), "hpd_region_us": median_us(hpd),
            "numpy_step_us": median_us(numpy_step)}


def plot(rows: list[dict[str, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = np.array([r["n"] for r in rows], dtype=float)
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, label in (("full_us", "full update (filter + ETI ambiguity set), wall"),
                       ("full_cpu_us", "full update, thread CPU time"),
                       ("hpd_region_us", "HPD region"), ("numpy_step_us", "NumPy model.step")):
        ax.loglog(n, [r[key] for r in rows], "o-", label=label)
    anchor = int(np.argmin(np.abs(n - 1000)))
    ax.loglog(n, rows[anchor]["full_cpu_us"] * n / n[anchor], "k:", label="linear growth")
    ax.axhline(200, color="grey", lw=0.8, ls="--", label="200 us target (N = 1000)")
    ax.set_xlabel("particles N")
    ax.set_ylabel("median time per step [us]")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    parser.add_argument("--repeats", type=int, default=5,
                        help="episodes of 60 steps per size (x 0.1 above 10,000 particles)")
    parser.add_argument("--no-plot", action="store_true")
    args = parser.parse_args()
    model, transitions = record(60)
    rows = []
    print(f"{'N':>8} {'full':>10} {'full CPU':>10} {'filter':>10} {'ETI+eq14':>10} {'HPD':>10} "
          f"{'np.step':>10} {'full/np.step':>12} {'full/N':>9}   [median us]")
    for n in args.sizes:
        repeats = max(1, args.repeats // 10) if n > 10_000 else args.repeats
        row = bench_size(model, transitions, n, repeats)
        rows.append(row)
        print(f"{n:>8} {row['full_us']:>10.1f} {row['full_cpu_us']:>10.1f} {row['filter_us']:>10.1f} "
              f"{row['eti_region_us']:>10.1f} {row['hpd_region_us']:>10.1f} "
              f"{row['numpy_step_us']:>10.1f} {row['full_us'] / row['numpy_step_us']:>12.2f} "
              f"{row['full_us'] / n * 1e3:>9.1f} ns")
    meta = {"machine": platform.machine(), "python": platform.python_version(),
            "load_average": os.getloadavg(), "steps": len(transitions),
            "threads": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS")}}
    (HERE / "bench_filter.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    if not args.no_plot:
        plot(rows, HERE / "bench_filter.png")
    print(f"load average during the run: {meta['load_average']}")


if __name__ == "__main__":
    main()
