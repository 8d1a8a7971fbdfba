"""Does the ambiguity set keep theta*, and is the particle filter calibrated?

Coverage (issue: "time-uniform coverage"): ``--episodes`` episodes with theta* drawn from
the prior, each in closed loop (the ``risk-averse`` agent acting, its own A_k) and under
random forcing (u uniform in [-10, 10] N, a standalone set). Per rule ("confidence-sequence",
the default, and the paper's eq. 14): the share of episodes with theta* in A_k for
*every* k <= 100 (the confidence sequence checked exactly, by replaying the transitions,
the paper's set as its box), and the median of radius(A_100) / radius(C_100), C_100 the
filter's current level-l ETI credible region.

Calibration: ``--trajectories`` recorded trajectories of each kind (closed loop with the
nominal MPC, random forcing, u = 0), theta* from the prior; on each, the filter with
resampling every step (the paper) and when the ESS falls below N/2 (the default preset),
against the exact grid posterior (:class:`GridPosterior`, 129 nodes, bulk 30 nats): the
posterior mass inside the filter's level-0.9 ETI box at k = 10, 50, 100.

    python benchmarks/coverage_ambiguity.py                       # 200 episodes, 8 + 8 + 8
    python benchmarks/coverage_ambiguity.py --episodes 20 --trajectories 3   # quick look

Writes ``coverage_ambiguity.json`` next to this file (figures and the command).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import riskmpc.envs  # noqa: F401  (registers the environment)
from riskmpc.agents import make_agent
from riskmpc.agents.estimation import AmbiguitySet, GridPosterior, ParticleFilter
from riskmpc.envs.model import CartPoleModel
from riskmpc.evaluation.run.rollout import PolicyAgent, Transitions, run_episode

HERE = Path(__file__).resolve().parent
MODEL = CartPoleModel()
STEPS, CHECKS = 100, (10, 50, 100)


def episode(theta: np.ndarray, seed: int, forcing: str) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """One episode's transitions ``(x, u as applied, x_next)``: the nominal MPC acting
    (``"closed-loop"``), u uniform in [-10, 10] N (``"random"``) or u = 0 (``"zero"``)."""
    env = gym.make("riskmpc/HiddenCartPole-v0")
    x, _ = env.reset(seed=seed, options={"params": tuple(theta)})
    if forcing == "closed-loop":
        agent = make_agent("nominal", MODEL)
    else:
        rng = np.random.default_rng(seed)
        agent = PolicyAgent(lambda _: np.array(
            [rng.uniform(-10.0, 10.0) if forcing == "random" else 0.0], dtype=np.float32))
    transitions = Transitions()
    run_episode(env, agent, x, seed=seed, observers=[transitions])
    return transitions.steps


def coverage(episodes: int, level: float, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    thetas = MODEL.sample_prior(rng, episodes)
    out = {}
    for forcing in ("closed-loop", "random"):
        for rule in ("confidence-sequence", "paper"):
            kept, ratios = 0, []
            for e, theta in enumerate(thetas):
                if forcing == "closed-loop":
                    # the agent's own set, checked after each act (it saw every transition so far)
                    env = gym.make("riskmpc/HiddenCartPole-v0")
                    x, _ = env.reset(seed=seed + e, options={"params": tuple(theta)})
                    agent = make_agent("risk-averse", MODEL, rule=rule, coverage=level, credible_level=level)
                    held: list[bool] = []
                    run_episode(env, agent, x, seed=seed + e,
                                observers=[lambda _, held=held, agent=agent, theta=theta:
                                           held.append(_holds(agent, theta))])
                    ok = all(held)
                    pf = agent.estimator.filter
                    final = agent.estimator.ambiguity_region()
                else:
                    steps = episode(theta, seed + e, "random")
                    pf = ParticleFilter(MODEL, 1000, rng=np.random.default_rng(seed + e),
                                        ess_threshold=0.5)
                    grid = GridPosterior(MODEL, coverage=level) if rule == "confidence-sequence" else None
                    amb = None if grid else AmbiguitySet(level, support=(MODEL.prior_low, MODEL.prior_high))
                    ok = True
                    for x, u, y in steps:
                        pf.update(x, u, y)
                        if grid is not None:
                            grid.update(x, u, y)
                            ok &= bool(grid.contains(theta))
                        else:
                            amb.update(pf.particles, pf.weights)
                            ok &= bool(amb.region.contains(theta))
                    final = grid.ambiguity_box() if grid is not None else amb.region
                kept += ok
                ratios.append(final.radius / pf.credible_region(level, "eti").radius)
            out[f"{forcing}/{rule}"] = {"episodes": episodes, "kept_theta_all_k": kept / episodes,
                                        "median_radius_ratio": float(np.median(ratios)),
                                        "p90_radius_ratio": float(np.percentile(ratios, 90))}
            print(f"{forcing:12s} {rule:20s} theta* in A_k for all k: {kept}/{episodes} "
                  f"({kept / episodes:.3f}); radius(A_100)/radius(C_100) median "
                  f"{np.median(ratios):.2f}, p90 {np.percentile(ratios, 90):.2f}", flush=True)
    return out


def _holds(agent, theta: np.ndarray) -> bool:
    estimator = agent.estimator
    if estimator.grid is not None:
        return bool(estimator.grid.contains(theta))
    return bool(estimator.ambiguity_region().contains(theta))


def calibration(trajectories: int, seed: int) -> dict:
    rng = np.random.default_rng(seed + 1)
    out = {}
    masses: dict[str, list[float]] = {"every step": [], "ess < N/2": []}
    for forcing in ("closed-loop", "random", "zero"):
        per = {key: [] for key in masses}
        for t in range(trajectories):
            theta = MODEL.sample_prior(rng, 1)[0]
            steps = episode(theta, seed + 1000 + t, forcing)
            grid = GridPosterior(MODEL, n_nodes=129, bulk=30.0)
            filters = {"every step": ParticleFilter(MODEL, 1000, rng=np.random.default_rng(t)),
                       "ess < N/2": ParticleFilter(MODEL, 1000, rng=np.random.default_rng(t),
                                                   ess_threshold=0.5)}
            for k, (x, u, y) in enumerate(steps, start=1):
                grid.update(x, u, y)
                for key, pf in filters.items():
                    pf.update(x, u, y)
                    if k in CHECKS:
                        low, high = pf.credible_region(0.9, "eti").bounding_box()
                        per[key].append(grid.mass(low, high))
        for key, values in per.items():
            v = np.array(values)
            masses[key].extend(values)
            out[f"{forcing}/{key}"] = {"pairs": len(v), "mean_mass": float(v.mean()),
                                       "share_ge_0.85": float(np.mean(v >= 0.85)),
                                       "min_mass": float(v.min())}
            print(f"{forcing:12s} resample {key:11s} mass in the level-0.9 box: mean "
                  f"{v.mean():.3f}, >= 0.85 in {np.mean(v >= 0.85):.2f} of {len(v)} "
                  f"(trajectory, k) pairs, min {v.min():.3f}", flush=True)
    for key, values in masses.items():
        v = np.array(values)
        out[f"all/{key}"] = {"pairs": len(v), "mean_mass": float(v.mean()),
                             "share_ge_0.85": float(np.mean(v >= 0.85)), "min_mass": float(v.min())}
        print(f"{'all':12s} resample {key:11s} mean {v.mean():.3f}, >= 0.85 in "
              f"{np.mean(v >= 0.85):.2f} of {len(v)}")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--trajectories", type=int, default=8, help="per kind of forcing")
    parser.add_argument("--level", type=float, default=0.9)
    parser.add_argument("--seed", type=int, default=20261216)
    parser.add_argument("--skip-coverage", action="store_true")
    parser.add_argument("--skip-calibration", action="store_true")
    args = parser.parse_args()
    start = time.time()
    result = {"command": " ".join(["python", "benchmarks/coverage_ambiguity.py", *sys.argv[1:]]),
              "level": args.level, "seed": args.seed}
    if not args.skip_calibration:
        result["calibration"] = calibration(args.trajectories, args.seed)
    if not args.skip_coverage:
        result["coverage"] = coverage(args.episodes, args.level, args.seed)
    result["wall_time_s"] = round(time.time() - start, 1)
    (HERE / "coverage_ambiguity.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {HERE / 'coverage_ambiguity.json'} ({result['wall_time_s']} s)")


if __name__ == "__main__":
    main()
