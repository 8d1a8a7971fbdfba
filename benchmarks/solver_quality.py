"""The compiled L-BFGS-B against SciPy's on planning problems recorded in closed loop.

Every solve (``PlanSolver.step`` or ``.solve``) of the MPC agents' episodes on the given
presets (default: the ``default`` preset and ``docs/prior-run/preset.toml``, theta* drawn from the prior) is
recorded, then solved again by SciPy's ``minimize(method="L-BFGS-B")`` from the same start
(the best of the clipped candidates), with the same objective (the aggregator's temperature
fixed as the compiled solve fixes it), iteration cap, evaluation cap and tolerances. It
prints how often the compiled solve's value is no worse than SciPy's, the largest relative
excess, and how often eq. 20 (never worse than the warm start) holds.

    python benchmarks/solver_quality.py
    python benchmarks/solver_quality.py --episodes 2 --presets default
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
from pathlib import Path

import numpy as np
from scipy.optimize import Bounds, minimize

from riskmpc.agents.mpc import kernels, solver
from riskmpc.agents.mpc.aggregation import temperature
from riskmpc.evaluation.config.presets import load_run_config
from riskmpc.evaluation.run.bench import step_times

AGENTS = ("risk-averse", "nominal", "stochastic", "cvar", "tube", "oracle")
PRESETS = ("default", str(Path(__file__).resolve().parents[1] / "docs/prior-run/preset.toml"))


def record(presets: list[str], agents: list[str], episodes: int) -> list[tuple]:
    """Run the episodes and return every solve's ``(solver, args, kwargs, result)``, in
    :meth:`PlanSolver.solve`'s arguments (the agents plan with :meth:`PlanSolver.step`,
    whose restarts are solve's ``guesses``)."""
    problems: list[tuple] = []
    original, original_step = solver.PlanSolver.solve, solver.PlanSolver.step

    def recording(self, *args, **kwargs):
        result = original(self, *args, **kwargs)
        problems.append((self, args, kwargs, result))
        return result

    def recording_step(self, x0, thetas, aggregator, warm, terminal_p, gains, n_warm, restarts,
                       scales=None, track_start=None):
        result, next_warm = original_step(self, x0, thetas, aggregator, warm, terminal_p, gains,
                                          n_warm, restarts, scales, track_start)
        bound = self.model.force_bound
        guesses = ((np.full(self.horizon, bound), np.full(self.horizon, -bound)) if restarts
                   else ())
        problems.append((self, (x0, thetas, aggregator, warm, terminal_p, guesses, scales,
                                track_start), {}, result))
        return result, next_warm

    solver.PlanSolver.solve, solver.PlanSolver.step = recording, recording_step
    try:
        for preset in presets:
            for agent in agents:
                config, _ = load_run_config(preset, agents=[agent])
                step_times(config, agent, episodes)
    finally:
        solver.PlanSolver.solve, solver.PlanSolver.step = original, original_step
    return problems


def scipy_value(plan_solver: solver.PlanSolver, args: tuple, kwargs: dict) -> float:
    """SciPy's L-BFGS-B on the recorded problem: its value, or the best start's if lower."""
    names = ("x0", "thetas", "aggregator", "warm", "terminal_p", "guesses", "scales",
             "track_start")
    call = {**dict(zip(names, args, strict=False)), **kwargs}
    thetas, agg = call["thetas"], call["aggregator"]
    scales = call.get("scales")
    scales = np.ones((len(thetas), 2)) if scales is None else scales
    weights = plan_solver.weights_for(call.get("track_start"))
    bound = plan_solver.model.force_bound
    starts = [np.clip(p, -bound, bound) for p in (call["warm"], *call.get("guesses", ()))]
    no_grad = np.zeros((0, 0))
    costs0 = kernels.plan_costs(call["x0"], starts[0], thetas, weights, call["terminal_p"],
                                no_grad, scales)
    agg = agg.__class__(agg.kind, agg.weights, agg.smoothing, agg.alpha,
                        temperature(costs0, agg.smoothing))
    grads = np.empty((len(thetas), plan_solver.horizon))

    def fun(z):
        costs = kernels.plan_costs(call["x0"], z, thetas, weights, call["terminal_p"], grads,
                                   scales)
        return agg(costs, grads)

    values = [fun(z)[0] for z in starts]
    z0 = starts[int(np.argmin(values))]
    tol = (solver.SUBOPTIMAL_TOLERANCE if plan_solver.policy == "suboptimal"
           else solver.OPTIMAL_TOLERANCE)
    n = plan_solver.max_iterations
    result = minimize(fun, z0, jac=True, method="L-BFGS-B",
                      bounds=Bounds(np.full(len(z0), -bound), np.full(len(z0), bound)),
                      options={"maxiter": n, "maxfun": 4 * n + 10, "maxcor": solver.MEMORY,
                               "maxls": solver.MAX_LINE_SEARCH, **tol})
    return float(min(result.fun, min(values)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=list(PRESETS))
    parser.add_argument("--agents", nargs="+", default=list(AGENTS))
    parser.add_argument("--episodes", type=int, default=1, help="per preset and agent")
    args = parser.parse_args()
    problems = record(args.presets, args.agents, args.episodes)
    ours = np.array([r.value for *_, r in problems])
    warm = np.array([r.warm_value for *_, r in problems])
    theirs = np.array([scipy_value(s, a, k) for s, a, k, _ in problems])
    excess = (ours - theirs) / np.maximum(np.abs(theirs), 1e-300)
    n = len(problems)
    print(f"{n} planning problems recorded ({', '.join(args.agents)}; presets "
          f"{', '.join(Path(p).stem for p in args.presets)}; {args.episodes} episode(s) each)")
    print(f"compiled value <= SciPy's:            {np.sum(ours <= theirs):6d} "
          f"({100 * np.mean(ours <= theirs):.2f} %)")
    for tol in (1e-12, 1e-10, 1e-8, 1e-6):
        print(f"compiled worse by > {tol:.0e} relative:  {np.sum(excess > tol):6d} "
              f"(no worse within it: {100 * np.mean(excess <= tol):.2f} %)")
    print(f"largest relative excess over SciPy:   {excess.max():.3e}")
    print(f"compiled better by > 1e-6 relative:   {np.sum(excess < -1e-6):6d}")
    print(f"eq. 20 (value <= warm start's value): {np.sum(ours <= warm):6d} "
          f"({100 * np.mean(ours <= warm):.2f} %)")


if __name__ == "__main__":
    main()
