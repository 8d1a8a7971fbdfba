"""CPU time per control step of each MPC agent, against another install in the same run.

Each agent runs ``--episodes`` closed-loop episodes of the registered environment with its
own defaults (theta* = (0.2, 0.5) or ``--theta M L``, seeds 0, 1, ...), after one untimed
warm-up episode, through the harness's episode loop; ``act()`` is timed with the thread's CPU clock. With
``--baseline PYTHON`` (the interpreter of another riskmpc install, e.g. an older commit's
venv) the same measurement runs in that interpreter too, the two alternating ``--rounds``
times, and the table gives the median CPU time per step of both and their ratio
(baseline / this). Only the public API is used
(``gym.make``, ``make_agent``, ``run_episode``), so any riskmpc version can be the baseline.

    python benchmarks/step_cost.py
    python benchmarks/step_cost.py --baseline ../old/venv/bin/python --rounds 3
    python benchmarks/step_cost.py --baseline ../old/venv/bin/python --theta 0.05 1.0
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import statistics
import subprocess
import sys

AGENTS = ("risk-averse", "nominal", "stochastic", "cvar", "tube", "oracle")
THETA = (0.2, 0.5)  # the hidden (m, l) [kg, m]


def measure(agents: list[str], episodes: int,
            theta: tuple[float, float] = THETA) -> dict[str, dict[str, float]]:
    """Per agent: median CPU time per ``act`` [s] and the episodes that ended upright."""
    import gymnasium as gym
    import numpy as np

    import riskmpc.envs  # noqa: F401  (registers the environment)
    from riskmpc.agents import make_agent
    try:
        from riskmpc.evaluation.run.rollout import run_episode
    except ImportError:  # an install from before evaluation/ had sub-packages
        from riskmpc.evaluation.rollout import run_episode  # type: ignore[no-redef]

    out = {}
    for name in agents:
        env = gym.make("riskmpc/HiddenCartPole-v0")
        model = env.unwrapped.model
        times: list[float] = []
        upright = 0
        for episode in range(-1, episodes):  # -1: the untimed warm-up episode
            seed = 1000 if episode < 0 else episode
            obs, _ = env.reset(seed=seed, options={"params": theta})
            agent = make_agent(name, model, **({"params": theta} if name == "oracle" else {}))
            steps: list = []
            run_episode(env, agent, obs, seed=seed, observers=[steps.append], cpu_time=True)
            if episode >= 0:
                times += [step.act_cpu_time for step in steps]
                upright += int(abs(float(steps[-1].next_observation[2]) - np.pi) < 0.2)
        out[name] = {"cpu_per_step": statistics.median(times), "upright": upright,
                     "steps": len(times)}
    return out


def _run(python: str, agents: list[str], episodes: int,
         theta: tuple[float, float]) -> dict[str, dict[str, float]]:
    result = subprocess.run([python, __file__, "--measure", "--episodes", str(episodes),
                             "--theta", *map(str, theta), "--agents", *agents],
                            capture_output=True, text=True)
    if result.returncode != 0:
        sys.exit(f"step_cost: {python} failed:\n{result.stderr[-2000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", nargs="+", default=list(AGENTS))
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3, help="alternations with the baseline")
    parser.add_argument("--baseline", default=None, help="python of another riskmpc install")
    parser.add_argument("--theta", nargs=2, type=float, default=THETA, metavar=("M", "L"),
                        help="the hidden (m [kg], l [m]) (default: 0.2 0.5)")
    parser.add_argument("--measure", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    theta = (float(args.theta[0]), float(args.theta[1]))
    if args.measure:
        print(json.dumps(measure(args.agents, args.episodes, theta)))
        return
    pythons = {"this": sys.executable}
    if args.baseline:
        pythons["baseline"] = args.baseline
    rounds: dict[str, list[dict]] = {key: [] for key in pythons}
    for _ in range(args.rounds):
        for key, python in pythons.items():
            rounds[key].append(_run(python, args.agents, args.episodes, theta))
    header = f"{'agent':<12} {'this [ms]':>10} {'upright':>8}"
    if args.baseline:
        header += f" {'baseline [ms]':>14} {'upright':>8} {'ratio':>7} {'range':>13}"
    print(f"CPU time per act(), median over steps; median of {args.rounds} alternating rounds, "
          f"{args.episodes} episodes each; theta* = {theta}")
    print(header)
    for name in args.agents:
        this = [r[name]["cpu_per_step"] for r in rounds["this"]]
        line = (f"{name:<12} {1e3 * statistics.median(this):>10.3f} "
                f"{rounds['this'][0][name]['upright']:>5}/{args.episodes:<2}")
        if args.baseline:
            base = [r[name]["cpu_per_step"] for r in rounds["baseline"]]
            ratios = [b / t for b, t in zip(base, this, strict=True)]
            line += (f" {1e3 * statistics.median(base):>14.3f} "
                     f"{rounds['baseline'][0][name]['upright']:>5}/{args.episodes:<2}"
                     f" {statistics.median(ratios):>6.2f}x {min(ratios):>5.2f}-{max(ratios):<5.2f}")
        print(line)


if __name__ == "__main__":
    main()
