"""Our risk-averse MPC against the same problem solved by CasADi/IPOPT, on paired episodes.

Both controllers (the registered agents ``risk-averse`` and ``risk-averse-ipopt``) get the
preset's ``risk-averse`` config and run through the harness's ``run_task``, so episode i
has the same true theta, env seed (noise) and agent seed (estimator) for both
(``riskmpc.evaluation.config.seeding``). The episodes alternate between the two controllers, so
machine load affects both alike; one untimed warm-up episode of each comes first (numba
compilation, CasADi's NLP build). Prints the per-step wall time of ``act`` (median, p95)
of each and their ratio, the harness's closed-loop metrics of both and the paired
Wilcoxon signed-rank tests (``riskmpc.evaluation.analysis.summary``; differences are ours - peer);
saves JSON after every episode (the harness's records, each with its
per-step ``act_time`` [s]).

    OMP_NUM_THREADS=1 python benchmarks/peer_comparison.py --episodes 50
    python benchmarks/peer_comparison.py --episodes 5 --preset paper --out peer_paper.json
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: threaded BLAS slows L-BFGS-B ~40x here

import argparse
import dataclasses
import json
import time
from typing import Any

import numpy as np

from riskmpc.agents.mpc.peer_casadi import HESSIANS, RiskAverseIpoptMPC
from riskmpc.agents.registry import config_keys
from riskmpc.evaluation.analysis.summary import metric_values, paired_tests, summarise
from riskmpc.evaluation.config.presets import RunConfig, load_run_config
from riskmpc.evaluation.report.report import format_table
from riskmpc.evaluation.run.bench import machine, step_stats
from riskmpc.evaluation.run.episode import run_task, tasks_for

AGENTS = ("risk-averse", "risk-averse-ipopt")
METRICS = ("total_cost", "tracking_error", "violations", "success", "solver_failures")


def paired_config(preset: str, episodes: int, seed: int, theta: str, hessian: str) -> RunConfig:
    """The preset's run with both agents on the ``risk-averse`` config (the peer with the keys
    it takes, :func:`~riskmpc.agents.registry.config_keys`, and IPOPT's ``hessian``);
    ``theta`` "prior" draws the true theta per episode."""
    config, _ = load_run_config(preset, agents=list(AGENTS), episodes=episodes, seed=seed)
    ours = dict(config.agent_configs.get(AGENTS[0], {}))
    peer_keys = config_keys(RiskAverseIpoptMPC) or set()
    env = dataclasses.replace(config.env, params=None) if theta == "prior" else config.env
    return dataclasses.replace(config, env=env, agent_configs={
        AGENTS[0]: ours,
        AGENTS[1]: {**{k: v for k, v in ours.items() if k in peer_keys}, "ipopt_hessian": hessian}})


def summary(records: list[dict[str, Any]], act_times: dict[str, list[float]], dt: float) -> dict:
    """Step-time statistics [ms] per agent and their ratio peer / ours, the harness's
    metric statistics and paired tests (ours - peer) of the ok episodes in ``records``."""
    values = metric_values(records, list(AGENTS))
    stats = summarise(values)
    tests, note = paired_tests(values, [AGENTS[1]])
    out: dict[str, Any] = {"agents": {
        name: {**step_stats(np.array(act_times[name]), dt),
               "metrics": {m: dataclasses.asdict(stats[name][m]) for m in METRICS}}
        for name in AGENTS}}
    ours, peer = (out["agents"][n] for n in AGENTS)
    for q in ("median", "p95"):
        out[f"time_ratio_{q}"] = peer[f"wall_ms_{q}"] / ours[f"wall_ms_{q}"]
    out["paired_tests"] = [dataclasses.asdict(t) for t in tests]
    out["paired_tests_note"] = note
    costs = values[AGENTS[0]]["total_cost"], values[AGENTS[1]]["total_cost"]
    out["peer_lower_cost"] = sum(costs[1][e] < c for e, c in costs[0].items() if e in costs[1])
    return out


def report(s: dict, records: list[dict[str, Any]]) -> str:
    """The summary as text: step times, metrics table, time ratio and paired tests."""
    lines = [f"{'agent':18s} {'median ms':>9s} {'p95 ms':>8s} {'p99 ms':>8s} {'dt/step':>7s}"]
    for name, a in s["agents"].items():
        lines.append(f"{name:18s} {a['wall_ms_median']:9.2f} {a['wall_ms_p95']:8.2f} "
                     f"{a['wall_ms_p99']:8.2f} {a['real_time_factor']:7.2f}")
    lines.append(format_table(summarise(metric_values(records, list(AGENTS))), METRICS))
    lines.append(f"step time ratio peer/ours: median {s['time_ratio_median']:.1f}x, "
                 f"p95 {s['time_ratio_p95']:.1f}x")
    for t in s["paired_tests"]:
        p = "n/a" if t["p_value"] is None else f"{t['p_value']:.3g}"
        lines.append(f"paired {t['metric']} ours - peer: median {t['median_difference']:.4g} over "
                     f"{t['n']} episodes, Wilcoxon p = {p} {t['note']}".rstrip())
    lines.append(f"peer lower total cost in {s['peer_lower_cost']} episodes"
                 + (f"; {s['paired_tests_note']}" if s["paired_tests_note"] else ""))
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--preset", default="default", help="preset name or TOML file")
    parser.add_argument("--theta", choices=("fixed", "prior"), default="fixed",
                        help="fixed: the preset's theta*; prior: drawn per episode")
    parser.add_argument("--seed", type=int, default=0, help="root seed")
    parser.add_argument("--peer-hessian", choices=HESSIANS, default=HESSIANS[0],
                        help="IPOPT's Hessian for the peer (see peer_casadi.build_epigraph_nlp)")
    parser.add_argument("--out", default="peer_comparison.json", help="JSON file to write")
    parser.add_argument("--verbose", action="store_true", help="one line per episode")
    args = parser.parse_args()
    config = paired_config(args.preset, args.episodes, args.seed, args.theta, args.peer_hessian)
    dt = config.env.model().dt
    meta = {"preset": args.preset, "run_config": config.to_json(), "peer_hessian": args.peer_hessian,
            "theta": args.theta, "seed": args.seed, "machine": machine(),
            "threads": os.environ["OMP_NUM_THREADS"]}
    for task in tasks_for(config, [(a, args.episodes) for a in AGENTS]):
        run_task(task)  # warm-up, untimed: episode index past the run's
    records: list[dict[str, Any]] = []
    act_times: dict[str, list[float]] = {a: [] for a in AGENTS}
    start = time.perf_counter()
    for task in tasks_for(config, [(a, e) for e in range(args.episodes) for a in AGENTS]):
        outcome = run_task(task)
        rec = outcome.record
        records.append(rec)
        if outcome.trajectory is None:
            print(f"episode {task.episode} {task.agent} failed: {rec['error']}", flush=True)
            continue
        rec["act_time"] = outcome.trajectory.act_time.tolist()  # per step [s]
        act_times[task.agent] += rec["act_time"]
        if args.verbose:
            m = rec["metrics"]
            print(f"episode {task.episode:3d} {task.agent:18s} theta={rec['theta_true']} cost "
                  f"{m['total_cost']:9.1f} success {m['success']:.0f} violations "
                  f"{m['violations']:.0f} median step {m['act_time_median'] * 1e3:.1f} ms", flush=True)
        if task.agent == AGENTS[-1] and all(act_times.values()):
            s = summary(records, act_times, dt)
            with open(args.out, "w") as f:
                json.dump({**meta, "episodes": task.episode + 1, "summary": s,
                           "per_episode": records}, f, default=float)
    print(f"preset {args.preset} {config.agent_configs[AGENTS[0]]}, peer Hessian "
          f"{args.peer_hessian}, theta {args.theta}, {args.episodes} paired episodes, root seed "
          f"{args.seed}, load average {meta['machine']['load_average'][0]:.2f}, "
          f"{time.perf_counter() - start:.0f} s")
    print(report(s, records))
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
