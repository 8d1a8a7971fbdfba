"""Wall time of one control step per MPC agent, and how it grows with N and scenarios.

One control step = filter update + scenarios / ambiguity set + solve (what ``act`` does),
timed in closed loop on the episodes of a preset (``riskmpc.evaluation.run.bench``: the
preset's plant, seeds and agent configs, one untimed warm-up episode per agent), single
process, single-threaded BLAS. Prints median / p95 / p99 / max [ms] and the thread CPU
median per agent, then with ``--sweep`` the risk-averse step against the horizon N and
the scenario count S (with the CPU-time ratio to the smallest setting, measured in the
same run). ``benchmarks/step_cost.py`` compares the step with another install's;
``benchmarks/solver_quality.py`` the compiled L-BFGS-B with SciPy's.
``riskmpc bench`` prints the per-agent table for several presets at once.

    python benchmarks/bench_mpc.py                      # default preset, its agents
    python benchmarks/bench_mpc.py --preset paper
    python benchmarks/bench_mpc.py --episodes 3 --sweep
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: threaded BLAS slows L-BFGS-B ~40x here

import argparse

from riskmpc.evaluation.config.presets import load_run_config
from riskmpc.evaluation.run.bench import agent_table, bench_agents, step_stats, step_times

SWEEPS = (("horizon", (5, 10, 15, 20, 30)), ("n_scenarios", (1, 4, 9, 16, 25)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default", help="preset name or TOML file")
    parser.add_argument("--agents", nargs="+", default=None, help="default: the preset's agents")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--sweep", action="store_true", help="also sweep N and S (risk-averse)")
    args = parser.parse_args()
    rows, skipped = bench_agents([args.preset], args.agents, args.episodes)
    print(f"preset {args.preset}; {args.episodes} episodes per agent after a warm-up")
    print(agent_table(rows))
    if skipped:
        print(f"skipped (not installed or not loadable): {', '.join(skipped)}")
    if not args.sweep:
        return
    config, _ = load_run_config(args.preset, agents=["risk-averse"])
    dt = config.env.model().dt
    for key, values in SWEEPS:
        print(f"risk-averse step vs {key} (other settings: preset {args.preset})")
        base = None
        for value in values:
            times = step_times(config, "risk-averse", args.episodes, {key: value})
            s = step_stats(times[:, 0], dt, times[:, 1])
            base = base or s["cpu_ms_median"]
            print(f"  {key}={value:3d}  wall median {s['wall_ms_median']:7.2f} ms  p99 "
                  f"{s['wall_ms_p99']:7.2f} ms  cpu median {s['cpu_ms_median']:6.2f} ms  "
                  f"x{s['cpu_ms_median'] / base:5.2f}")


if __name__ == "__main__":
    main()
