"""Paired closed-loop comparison of the MPC agents (until the evaluation harness lands).

Episode i uses, for every agent, the same true theta, the same env seed (noise sequence)
and the same agent seed (estimator), all spawned from one root seed. Prints, per agent,
the paper's four metrics (total cost, tracking error = mean (q - pi)^2, final estimation
error ||theta_hat - theta*||, angle-constraint violations) as mean +- std, the swing-up
success rate (|q - pi| < 0.2 rad over the last 20 steps), the cost ratio to the oracle
(mean of the paired ratios) and the control step time (median / p99).

    python benchmarks/closed_loop.py --episodes 50 --theta fixed
    python benchmarks/closed_loop.py --episodes 50 --theta prior --agents risk-averse oracle
    python benchmarks/closed_loop.py --preset paper
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: threaded BLAS slows L-BFGS-B ~40x here

import argparse
import ast
import math
import time

import gymnasium as gym
import numpy as np

import riskmpc.envs  # noqa: F401  (registers the environment)
from riskmpc.agents import make_agent

AGENTS = ("nominal", "tube", "stochastic", "risk-averse", "cvar", "oracle")
PRESETS = {"default": {},
           "paper": {"horizon": 5, "terminal_cost": "stage", "policy": "optimal",
                     "max_iterations": 200, "restarts": False, "n_particles": 1000,
                     "level": 0.9, "region": "eti", "n_scenarios": 9}}


def run_episode(name: str, config: dict, theta: tuple[float, float], env_seed: int,
                agent_seed: int) -> dict:
    """One 100-step episode; returns its metrics and step times [s]."""
    env = gym.make("riskmpc/HiddenCartPole-v0")
    obs, _ = env.reset(seed=env_seed, options={"params": theta})
    extra = {"params": theta} if name == "oracle" else {}
    agent = make_agent(name, env.unwrapped.model, **config, **extra)
    agent.reset(obs, seed=agent_seed)
    total, qs, violations, times, diag = 0.0, [], 0, [], {}
    while True:
        start = time.perf_counter()
        action = agent.act(obs)
        times.append(time.perf_counter() - start)
        diag = agent.diagnostics()
        obs, reward, terminated, truncated, info = env.step(action)
        total -= reward
        qs.append(obs[2])
        violations += info["constraint_violation"]
        if terminated or truncated:
            break
    qs = np.array(qs)
    estimate = diag.get("estimate", np.full(2, np.nan))
    return {"cost": total, "tracking": float(np.mean((qs - math.pi) ** 2)),
            "estimation": float(np.linalg.norm(np.asarray(estimate) - np.asarray(theta))),
            "violations": violations,
            "success": bool(np.all(np.abs(qs[-20:] - math.pi) < 0.2)),
            "failures": diag.get("solver_failures", 0), "times": times}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", nargs="+", default=list(AGENTS))
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--theta", choices=("fixed", "prior"), default="fixed",
                        help="fixed: theta* = (0.2, 0.5); prior: drawn per episode")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="default")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="extra config for every agent, e.g. horizon=20")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args()
    config = dict(PRESETS[args.preset])
    for item in args.set:
        key, _, value = item.partition("=")
        try:
            config[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            config[key] = value
    root = np.random.SeedSequence(args.seed)
    episodes = []
    for child in root.spawn(args.episodes):
        env_seed, agent_seed, theta_seed = (int(s.generate_state(1)[0]) for s in child.spawn(3))
        if args.theta == "fixed":
            theta = (0.2, 0.5)
        else:
            model = gym.make("riskmpc/HiddenCartPole-v0").unwrapped.model
            theta = tuple(float(v) for v in model.sample_prior(np.random.default_rng(theta_seed)))
        episodes.append((theta, env_seed, agent_seed))
    results = {}
    for name in args.agents:
        results[name] = []
        for theta, env_seed, agent_seed in episodes:
            r = run_episode(name, config, theta, env_seed, agent_seed)
            results[name].append(r)
            if args.verbose:
                print(f"{name:12s} theta=({theta[0]:.3f}, {theta[1]:.3f}) cost {r['cost']:9.1f} "
                      f"success {r['success']} violations {r['violations']}", flush=True)
    print(f"preset {args.preset} {config}, theta {args.theta}, {args.episodes} episodes, seed {args.seed}")
    header = (f"{'agent':12s} {'total cost':>18s} {'tracking':>14s} {'est. error':>14s} "
              f"{'violations':>12s} {'success':>8s} {'cost/oracle':>11s} {'median ms':>9s} "
              f"{'p99 ms':>7s} {'fails':>5s}")
    print(header)
    oracle = results.get("oracle")
    for name, rs in results.items():
        def stat(key: str) -> str:
            v = np.array([r[key] for r in rs], float)
            return f"{v.mean():.3g} +- {v.std():.2g}"
        ratio = "-"
        if oracle is not None:
            ratio = f"{np.mean([r['cost'] / o['cost'] for r, o in zip(rs, oracle)]):.3f}"
        times = np.concatenate([r["times"] for r in rs]) * 1e3
        print(f"{name:12s} {stat('cost'):>18s} {stat('tracking'):>14s} {stat('estimation'):>14s} "
              f"{stat('violations'):>12s} {np.mean([r['success'] for r in rs]):8.2f} {ratio:>11s} "
              f"{np.median(times):9.2f} {np.percentile(times, 99):7.2f} "
              f"{sum(r['failures'] for r in rs):5d}")


if __name__ == "__main__":
    main()
