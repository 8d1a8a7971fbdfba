"""Our risk-averse MPC against the same problem solved by CasADi/IPOPT, on paired episodes.

Both controllers (``risk-averse`` and ``risk-averse-ipopt``) get the same config and, in
episode i, the same true theta, env seed (noise) and agent seed (estimator), derived from
``SeedSequence([root, i])`` (the harness's ``riskmpc.evaluation.seeding`` when installed,
else the same derivation here). The episodes alternate between the two controllers, so
machine load affects both alike. Prints the per-step wall time (median, p95) of each and
their ratio, the closed-loop metrics of both (total cost, tracking error = mean (q - pi)^2,
violations = steps with |q| > pi, success = |q - pi| < 0.2 over the last 20 steps) and the
paired total-cost difference with a Wilcoxon signed-rank test; saves JSON after every episode.

    OMP_NUM_THREADS=1 python benchmarks/peer_comparison.py --episodes 50
    python benchmarks/peer_comparison.py --episodes 5 --preset paper --out peer_paper.json
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: threaded BLAS slows L-BFGS-B ~40x here

import argparse
import json
import platform
import sys
import time

import numpy as np
from scipy.stats import wilcoxon

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from closed_loop import PRESETS, run_episode  # noqa: E402  (the MPC helper's episode loop)

from riskmpc.agents.mpc.peer_casadi import HESSIANS  # noqa: E402
from riskmpc.envs.model import CartPoleModel  # noqa: E402

AGENTS = ("risk-averse", "risk-averse-ipopt")
METRICS = ("cost", "tracking", "violations", "success", "failures")


def episode_seeds(root: int, episode: int) -> tuple[int, int, int]:
    """``(env, theta, agent)`` seeds of episode ``episode``: ``SeedSequence([root, episode])``."""
    try:
        from riskmpc.evaluation.seeding import episode_seeds as harness_seeds
    except ImportError:
        children = np.random.SeedSequence([int(root), int(episode)]).spawn(3)
        env, theta, agent = (int(c.generate_state(1)[0]) for c in children)
        return env, theta, agent
    seeds = harness_seeds(root, episode)
    return seeds.env, seeds.theta, seeds.agent


def summarise(results: dict[str, list[dict]]) -> dict:
    """Per-agent step-time quantiles [ms] and metric means/stds, the time ratio and the
    paired Wilcoxon test of total cost (peer minus ours)."""
    out: dict = {"agents": {}}
    for name, rows in results.items():
        times = np.concatenate([r["times"] for r in rows]) * 1e3
        agent = {"step_ms_median": float(np.median(times)), "step_ms_p95": float(np.percentile(times, 95)),
                 "step_ms_p99": float(np.percentile(times, 99)), "real_time_factor":
                 float(CartPoleModel().dt * 1e3 / np.median(times))}
        for key in METRICS:
            values = np.array([r[key] for r in rows], float)
            agent[key] = {"mean": float(values.mean()), "std": float(values.std())}
        out["agents"][name] = agent
    ours, peer = (out["agents"][n] for n in AGENTS)
    out["time_ratio_median"] = peer["step_ms_median"] / ours["step_ms_median"]
    out["time_ratio_p95"] = peer["step_ms_p95"] / ours["step_ms_p95"]
    diff = np.array([p["cost"] - o["cost"] for o, p in zip(*(results[n] for n in AGENTS))])
    out["cost_difference"] = {"mean": float(diff.mean()), "median": float(np.median(diff)),
                              "peer_better": int(np.sum(diff < 0)), "n": len(diff)}
    out["wilcoxon_p"] = float(wilcoxon(diff).pvalue) if np.any(diff != 0) and len(diff) > 1 else None
    return out


def report(summary: dict) -> str:
    """The summary as a table."""
    lines = [f"{'agent':18s} {'median ms':>9s} {'p95 ms':>8s} {'dt/step':>7s} {'total cost':>17s} "
             f"{'tracking':>13s} {'violations':>11s} {'success':>7s} {'fails':>5s}"]
    for name, a in summary["agents"].items():
        def ms(key: str) -> str:
            return f"{a[key]['mean']:.4g} +- {a[key]['std']:.2g}"
        lines.append(f"{name:18s} {a['step_ms_median']:9.2f} {a['step_ms_p95']:8.2f} "
                     f"{a['real_time_factor']:7.2f} {ms('cost'):>17s} {ms('tracking'):>13s} "
                     f"{ms('violations'):>11s} {a['success']['mean']:7.2f} {a['failures']['mean']:5.2f}")
    d = summary["cost_difference"]
    p = summary["wilcoxon_p"]
    lines.append(f"step time ratio peer/ours: median {summary['time_ratio_median']:.1f}x, "
                 f"p95 {summary['time_ratio_p95']:.1f}x")
    lines.append(f"paired total cost peer - ours: mean {d['mean']:.4g}, median {d['median']:.4g}, "
                 f"peer lower in {d['peer_better']}/{d['n']}, Wilcoxon p = "
                 f"{'n/a' if p is None else f'{p:.3g}'}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="default")
    parser.add_argument("--theta", choices=("fixed", "prior"), default="fixed",
                        help="fixed: theta* = (0.2, 0.5); prior: drawn per episode")
    parser.add_argument("--seed", type=int, default=0, help="root seed")
    parser.add_argument("--peer-hessian", choices=HESSIANS, default=HESSIANS[0],
                        help="IPOPT's Hessian for the peer (see peer_casadi.build_epigraph_nlp)")
    parser.add_argument("--out", default="peer_comparison.json", help="JSON file to write")
    parser.add_argument("--verbose", action="store_true", help="one line per episode")
    args = parser.parse_args()
    config = dict(PRESETS[args.preset])
    configs = {AGENTS[0]: config, AGENTS[1]: {**config, "ipopt_hessian": args.peer_hessian}}
    model = CartPoleModel()
    results: dict[str, list[dict]] = {name: [] for name in AGENTS}
    meta = {"preset": args.preset, "config": config, "peer_hessian": args.peer_hessian, "theta": args.theta, "seed": args.seed,
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                       f"Python {platform.python_version()}",
            "threads": os.environ["OMP_NUM_THREADS"]}
    start = time.perf_counter()
    for i in range(args.episodes):
        env_seed, theta_seed, agent_seed = episode_seeds(args.seed, i)
        theta = (0.2, 0.5) if args.theta == "fixed" else tuple(
            float(v) for v in model.sample_prior(np.random.default_rng(theta_seed)))
        for name in AGENTS:
            row = run_episode(name, configs[name], theta, env_seed, agent_seed)
            results[name].append(row)
            if args.verbose:
                print(f"episode {i:3d} {name:18s} theta=({theta[0]:.3f}, {theta[1]:.3f}) cost "
                      f"{row['cost']:9.1f} success {row['success']} violations {row['violations']} "
                      f"median step {np.median(row['times']) * 1e3:.1f} ms", flush=True)
        summary = summarise(results)
        with open(args.out, "w") as f:
            json.dump({**meta, "episodes": i + 1, "summary": summary,
                       "per_episode": {n: [{k: (v if k != "times" else list(map(float, v)))
                                            for k, v in r.items()} for r in rows]
                                       for n, rows in results.items()}}, f, default=float)
    print(f"preset {args.preset} {config}, peer Hessian {args.peer_hessian}, theta {args.theta}, {args.episodes} paired episodes, "
          f"root seed {args.seed}, {meta['machine']}, {time.perf_counter() - start:.0f} s")
    print(report(summary))
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
