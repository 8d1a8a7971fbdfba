"""Growth curves: where the time of one risk-averse control step goes.

1. MPC: for horizons N = 5, 10, 20, 40 and S = 1, 5, 9, 25 scenarios (points of an ETI box
   around theta* = (0.2, 0.5), as the ambiguity set gives them), the time of one planning
   cost + gradient evaluation (``kernels.plan_costs``) and of one full L-BFGS-B solve
   (``PlanSolver`` with the agent's default policy and iteration caps) from three fixed
   states: at rest hanging down, mid-swing (energy terminal cost, with the agent's
   restarts +-u_max) and near upright (LQR terminal cost). With ``--peer``, the
   CasADi/IPOPT peer's solve of the same problems on N <= 20, S <= 9.
2. Estimation: one particle-filter update (``ParticleFilter.update``) and one ambiguity-set
   update (``AmbiguitySet.update``, ETI and HPD) for 100 ... 100,000 particles, on
   transitions of a simulated episode.
3. A control step of the ``risk-averse`` agent at the default and paper presets, split
   into solve time and the rest (filter, ambiguity set, LQR lookup, warm start).

Medians over repeats; saves JSON and a PNG of the growth curves. (``bench_mpc.py --sweep``
times whole closed-loop steps against N and S one at a time; this script separates the
kernel, the solve and the estimator on the full grid.)

    OMP_NUM_THREADS=1 python benchmarks/bench_growth.py --out benchmarks/results/growth
    python benchmarks/bench_growth.py --quick      # a smoke run: few repeats, small grid
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: threaded BLAS slows L-BFGS-B ~40x here

import argparse
import json
import math
import platform
import time
from collections.abc import Callable

import numpy as np

from riskmpc.agents.estimation import AmbiguitySet, BoxRegion, ParticleFilter  # noqa: E402
from riskmpc.agents.mpc import Aggregator, MPCAgent, PlanningCost, PlanSolver, kernels, lqr_table  # noqa: E402
from riskmpc.envs.model import CartPoleModel  # noqa: E402

MODEL = CartPoleModel()
THETA = np.array([0.2, 0.5])
DEFAULT = MPCAgent.Config()  # the agent's default policy, iteration caps and weights
SWING = PlanningCost("energy", DEFAULT.energy_weight, cart_weight=DEFAULT.cart_weight)
# (name, x0, planning cost): the three regimes of a swing-up episode
STATES = (("rest", (0.0, 0.0, 0.0, 0.0), SWING), ("swing", (0.3, 0.5, 1.5, 2.0), SWING),
          ("catch", (0.1, 0.0, math.pi - 0.3, 0.5), PlanningCost("lqr")))


def median_time(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls [s] (after one warm-up call)."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def scenarios(n: int) -> np.ndarray:
    """``n`` points ``(S, 2)`` of an ETI-like box around theta* (ambiguity-set scenarios)."""
    return np.asarray(BoxRegion(THETA - [0.05, 0.1], THETA + [0.05, 0.1]).scenarios(n), float)


def mpc_growth(horizons: list[int], counts: list[int], repeats: int, peer: bool) -> list[dict]:
    """One row per (solver, N, S): eval time [s] and median solve time / iterations over STATES."""
    rows = []
    for n in horizons:
        for s in counts:
            thetas = scenarios(s)
            s_real = len(thetas)
            agg = Aggregator("max", np.full(s_real, 1.0 / s_real), smoothing=0.01)
            grad = np.empty((s_real, n))
            plan = np.random.default_rng(0).uniform(-5, 5, n)
            weights = STATES[1][2].weights(MODEL)
            zeros = np.zeros((s_real, 4, 4))
            evaluation = median_time(lambda: kernels.plan_costs(
                np.array(STATES[1][1]), plan, thetas, weights, zeros, grad, np.ones((s_real, 2))),
                20 * repeats)
            solvers = [("ours", lambda cost: PlanSolver(
                MODEL, n, cost, DEFAULT.policy, DEFAULT.max_iterations if cost is SWING
                else DEFAULT.catch_iterations, None))]
            if peer and n <= 20 and s <= 9:
                from riskmpc.agents.mpc.peer_casadi import IpoptPlanSolver, build_epigraph_nlp

                start = time.perf_counter()
                build_epigraph_nlp(n, s_real)
                build = time.perf_counter() - start
                solvers.append(("ipopt", lambda cost: IpoptPlanSolver(MODEL, n, cost)))
            for name, make in solvers:
                solve_times, iterations = [], []
                for _, x0, cost in STATES:
                    solver, x0 = make(cost), np.array(x0)
                    p, guesses = zeros, (np.full(n, MODEL.force_bound), np.full(n, -MODEL.force_bound))
                    if cost.terminal == "lqr":
                        p, guesses = lqr_table(MODEL).lookup(thetas)[0], ()
                    result = solver.solve(x0, thetas, agg, np.zeros(n), p, guesses)
                    iterations.append(result.iterations)
                    solve_times.append(median_time(
                        lambda: solver.solve(x0, thetas, agg, np.zeros(n), p, guesses), repeats))
                row = {"solver": name, "horizon": n, "n_scenarios": s_real,
                       "solve_s": float(np.median(solve_times)), "solve_s_by_state": solve_times,
                       "iterations": iterations}
                if name == "ours":
                    row["evaluation_s"] = evaluation
                else:
                    row["build_s"] = build
                rows.append(row)
                print(f"{name:5s} N={n:3d} S={s_real:3d} solve {row['solve_s'] * 1e3:9.2f} ms "
                      f"(iterations {iterations})"
                      + (f", one evaluation {evaluation * 1e6:8.1f} us" if name == "ours" else
                         f", build {build:.1f} s"), flush=True)
    return rows


def filter_growth(counts: list[int], repeats: int) -> list[dict]:
    """One row per particle count: median filter and ambiguity-set update times [s]."""
    rng = np.random.default_rng(0)
    xs, us = [np.zeros(4)], rng.uniform(-10, 10, repeats + 1)
    for u in us:
        xs.append(MODEL.step(xs[-1], u, THETA) + MODEL.noise_std * rng.standard_normal(4))
    rows = []
    for n in counts:
        pf = ParticleFilter(MODEL, n, rng=np.random.default_rng(1))
        support = (MODEL.prior_low, MODEL.prior_high)
        sets = {kind: AmbiguitySet(0.9, kind, 9, support=support) for kind in ("eti", "hpd")}
        filter_times, set_times = [], {kind: [] for kind in sets}
        for k in range(repeats + 1):
            start = time.perf_counter()
            pf.update(xs[k], us[k], xs[k + 1])
            filter_times.append(time.perf_counter() - start)
            for kind, ambiguity in sets.items():
                start = time.perf_counter()
                ambiguity.update(pf.particles, pf.weights)
                set_times[kind].append(time.perf_counter() - start)
        row = {"n_particles": n, "filter_s": float(np.median(filter_times[1:]))}
        row.update({f"ambiguity_{kind}_s": float(np.median(t[1:])) for kind, t in set_times.items()})
        rows.append(row)
        print(f"particles {n:7d} filter {row['filter_s'] * 1e3:8.3f} ms, ambiguity set "
              f"ETI {row['ambiguity_eti_s'] * 1e3:8.3f} ms, HPD {row['ambiguity_hpd_s'] * 1e3:8.3f} ms",
              flush=True)
    return rows


def step_breakdown(presets: list[str]) -> list[dict]:
    """Mean step / solve / rest time [s] of episode 0 of ``risk-averse`` per preset (and
    medians), run by the harness's ``run_task`` with the preset's config.

    The times are the harness's ``act`` wall times and the agent-reported ``solve_time``;
    the first step (warm-up) is left out.
    """
    from riskmpc.evaluation.config.presets import load_run_config
    from riskmpc.evaluation.run.episode import run_task, tasks_for

    rows = []
    for preset in presets:
        config, _ = load_run_config(preset, agents=["risk-averse"], episodes=1)
        traj = run_task(tasks_for(config, [("risk-averse", 0)])[0]).trajectory
        steps, solves = traj.act_time[1:], traj.solve_time[1:]
        row = {"preset": preset, "step_mean_s": float(steps.mean()), "solve_mean_s": float(solves.mean()),
               "rest_mean_s": float((steps - solves).mean()), "step_median_s": float(np.median(steps)),
               "rest_median_s": float(np.median(steps - solves)),
               "solve_share": float(np.sum(solves) / np.sum(steps))}
        rows.append(row)
        print(f"risk-averse {preset:8s} mean step {row['step_mean_s'] * 1e3:7.2f} ms = solve "
              f"{row['solve_mean_s'] * 1e3:7.2f} ms + rest {row['rest_mean_s'] * 1e3:6.2f} ms "
              f"(median step {row['step_median_s'] * 1e3:.2f} ms, median rest "
              f"{row['rest_median_s'] * 1e3:.2f} ms); solve share {row['solve_share']:.2f}", flush=True)
    return rows


def plot(results: dict, path: str) -> None:
    """Three log-log panels: solve time vs N, evaluation time vs N*S, filter time vs particles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    mpc = results["mpc"]
    counts = sorted({r["n_scenarios"] for r in mpc})
    for i, s in enumerate(counts):
        for solver, style in (("ours", "-o"), ("ipopt", "--s")):
            rows = [r for r in mpc if r["n_scenarios"] == s and r["solver"] == solver]
            if rows:
                axes[0].plot([r["horizon"] for r in rows], [r["solve_s"] * 1e3 for r in rows], style,
                             color=f"C{i}", label=f"{solver}, S={s}")
    horizons = sorted({r["horizon"] for r in mpc})
    axes[0].set(xscale="log", yscale="log", xlabel="horizon N", ylabel="solve time [ms] (median)",
                title="MPC solve (L-BFGS-B; dashed: IPOPT peer)", xticks=horizons,
                xticklabels=[str(n) for n in horizons])
    axes[0].minorticks_off()
    axes[0].legend(fontsize=7)
    ours = [r for r in mpc if r["solver"] == "ours"]
    work = np.array([r["horizon"] * r["n_scenarios"] for r in ours])
    evals = np.array([r["evaluation_s"] * 1e6 for r in ours])
    axes[1].loglog(work, evals, "o")
    ref = np.sort(work)
    axes[1].loglog(ref, ref * evals[np.argmax(work)] / work.max(), "k--", label="linear in N*S")
    axes[1].set(xlabel="N * S", ylabel="cost + gradient evaluation [us]",
                title="planning kernel (one evaluation)")
    axes[1].legend()
    pf = results["filter"]
    n = np.array([r["n_particles"] for r in pf])
    for key, label in (("filter_s", "particle-filter update"), ("ambiguity_eti_s", "ambiguity set (ETI)"),
                       ("ambiguity_hpd_s", "ambiguity set (HPD)")):
        axes[2].loglog(n, [r[key] * 1e3 for r in pf], "o-", label=label)
    axes[2].loglog(n, n * pf[-1]["filter_s"] * 1e3 / n[-1], "k--", label="linear")
    axes[2].set(xlabel="particles", ylabel="time per update [ms] (median)", title="estimation")
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="growth", help="path prefix of the .json and .png files")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--peer", action="store_true", help="also time the CasADi/IPOPT peer")
    parser.add_argument("--quick", action="store_true", help="smoke run: small grid, 2 repeats")
    args = parser.parse_args()
    horizons, counts = ([5, 10], [1, 5]) if args.quick else ([5, 10, 20, 40], [1, 5, 9, 25])
    particles = [100, 1000] if args.quick else [100, 300, 1000, 3000, 10000, 30000, 100000]
    repeats = 2 if args.quick else args.repeats
    results = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                          f"Python {platform.python_version()}",
               "threads": os.environ["OMP_NUM_THREADS"]}
    results["mpc"] = mpc_growth(horizons, counts, repeats, args.peer)
    results["filter"] = filter_growth(particles, 3 * repeats)
    results["step"] = step_breakdown(["paper"] if args.quick else ["default", "paper"])
    with open(args.out + ".json", "w") as f:
        json.dump(results, f, indent=1)
    plot(results, args.out + ".png")
    print(f"saved {args.out}.json, {args.out}.png")


if __name__ == "__main__":
    main()
