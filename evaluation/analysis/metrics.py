"""Per-episode metrics (paper Section 7 and ours), each defined once, here.

Conventions for an episode of T steps (T = 100 in the paper), states x_0 .. x_T,
forces u_0 .. u_{T-1}, q_k the (unwrapped) pole angle of x_k:

- ``total_cost`` = sum_{k<T} c(x_k, u_k), the env's ``info["stage_cost"]`` (paper's c).
  An episode that the env *terminated* (the cart left a track with
  ``terminate_on_track_limit``) after T' < T_max steps also counts the steps it did not
  run, each at the stage cost of its last state at rest force, ``(T_max - T') c(x_T', 0)``,
  so that leaving the track early never looks cheap.
- ``terminated`` = 1 if the env ended the episode before its time limit, else 0.
- ``safe`` = 1 if the cart never left its track and the episode was not terminated
  (always 1 on an unbounded track), else 0.
- ``early_violations`` = #{k = 1..round(1 s / dt) : |q_k| > pi or |p_k| > track_limit}:
  constraint violations in the first second, while the posterior is widest.
- ``tracking_error`` = mean_{k=1..T} (q_k - pi)^2 [rad^2], over the post-step states.
- ``violations`` = #{k = 1..T : |q_k| > pi} (the env's ``info["constraint_violation"]``).
- ``track_violations`` = #{k = 1..T : |p_k| > track_limit} (``info["track_violation"]``;
  0 on an unbounded track); ``max_cart_position`` [m] = max_{k=1..T} |p_k|.
- ``success`` = 1 if the pole is *settled*: |q_k - pi| < 0.2 rad for the last 20
  post-step states (1 s at dt = 0.05 s), else 0 (0 for a terminated episode; so is
  ``upright``).
- ``upright`` = 1 if the pole is *held up*: |q_k - pi| < 0.5 rad for the post-step states
  of the last second (round(1 s / dt) states, 20 at dt = 0.05 s), else 0. A controller
  that swings the pole up and holds it loosely is upright but not a success.
- ``time_to_upright`` [s] = dt * k_up, where k_up is the smallest k in 1..T such that
  |q_j - pi| < 0.5 rad for every j = k .. T (the pole enters the upright band at step
  k_up and stays in it to the end); null if |q_T - pi| >= 0.5.
- ``estimation_error`` [-] = ||theta_hat_T - theta*_T||_2 (final, theta in (kg, m) units,
  against the theta in force at the end: with a ``param_schedule``, the last one);
  ``estimation_error_mean`` = ||theta_hat_k - theta*_k||_2 averaged over steps 1..T, each
  against the theta in force at step k; ``rel_error_mass`` / ``rel_error_length`` =
  |theta_hat_T - theta*_T| / theta*_T per component.
- ``coverage`` = 1 if the final credible region contains theta*_T, 0 if not.
- ``final_radius`` = eps_T, the last ambiguity radius.
- ``ambiguity_coverage`` = 1 if theta*_k (the theta in force at step k) lies in the
  (bounding box of the) ambiguity set A_k the planner used at *every* step k = 1..T, 0 if
  it left it once (a ``param_schedule``'s jump counts against the set until it follows);
  null for agents without an ambiguity set. The time-uniform set of ``risk-averse``
  promises this with probability >= its level; the paper's eq. 14 does not.
- ``crlb_least`` [-] = the Cramer-Rao bound on the std of any unbiased estimate of theta
  along the *least-informed direction* v of the episode's data: ``1 / sqrt(lambda_min)``
  of the Fisher information ``sum_k J_k^T J_k / sigma_w^2`` of its T transitions, each at
  the theta*_k it was simulated with
  (:class:`~riskmpc.agents.estimation.FisherInformation`; inf when the data carry no
  information, as for a pole hanging at rest: a blind region, the paper's Section 4.2);
  ``least_informed_mass`` = |v_m|, the mass component of that unit vector (1: the data
  identify m worst, 0: l). Computed by the harness from the trajectory, for every agent.
- ``misspecification_detected`` = 1 if the agent's misspecification test rejected at some
  step, 0 if never; null for agents without the test; ``detection_time`` [s] = dt * the
  first such step (null if none).
- ``solver_failures`` = the agent's last reported (cumulative) count of failed solves;
  ``iterations_mean`` = mean reported solver iterations per step; ``degenerate_steps`` =
  steps whose particle filter reported a degenerate weight set.
- ``act_time_median/p95/max`` [s]: wall time of ``agent.act`` per step, measured by the
  harness; ``solve_time_median`` [s]: the agent's own reported solve time per step.
- ``oracle_ratio`` = total_cost / the oracle's total_cost on the same episode (see the
  report). Not a regret: the oracle is a local MPC, no lower bound, and a learner can
  beat it in an episode (a ratio below 1). ``best_ratio`` = total_cost / the lowest
  total_cost of any agent on that episode (>= 1).

Each metric's physical range (``low``, ``high`` of :class:`MetricInfo`) and kind
(``fraction``: a 0/1 outcome per episode; ``count``: steps; ``continuous``) live in
:data:`METRICS`, the one place the report's intervals and plots take them from.

Agent diagnostics that are missing give NaN here and null in the results file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from riskmpc.envs.model import CartPoleModel
from riskmpc.evaluation.results.trajectory import Trajectory

SUCCESS_TOLERANCE = 0.2   # rad: settled
SUCCESS_WINDOW = 20       # last post-step states that must be settled
UPRIGHT_TOLERANCE = 0.5   # rad: held up
UPRIGHT_SECONDS = 1.0     # s: the last second must be held up
EARLY_SECONDS = 1.0       # s: the window of early_violations


@dataclass(frozen=True)
class MetricInfo:
    """How a metric is labelled in tables and plots, and the range of its values.

    Attributes:
        label, unit: for tables and axes.
        kind: ``"fraction"`` (0/1 per episode: Wilson interval), ``"count"`` (steps) or
            ``"continuous"``.
        low, high: the physical range of a value (and of any mean or interval of it).
        timing: wall-clock: varies between runs, excluded from exact comparisons.
    """

    label: str
    unit: str
    kind: str = "continuous"
    low: float = 0.0
    high: float = math.inf
    timing: bool = False


def _fraction(label: str) -> MetricInfo:
    return MetricInfo(label, "fraction", kind="fraction", high=1.0)


METRICS: dict[str, MetricInfo] = {
    "total_cost": MetricInfo("total cost", ""),
    "safe": _fraction("safe (never off the track)"),
    "terminated": _fraction("terminated (left the track)"),
    "early_violations": MetricInfo("violations in the first second", "steps", kind="count"),
    "tracking_error": MetricInfo("tracking error", "rad^2"),
    "estimation_error": MetricInfo("estimation error (final)", ""),
    "violations": MetricInfo("angle violations", "steps", kind="count"),
    "track_violations": MetricInfo("track violations", "steps", kind="count"),
    "max_cart_position": MetricInfo("largest |p|", "m"),
    "success": _fraction("success (settled, 0.2 rad)"),
    "upright": _fraction("upright (held, 0.5 rad)"),
    "time_to_upright": MetricInfo("time to upright (0.5 rad)", "s"),
    "estimation_error_mean": MetricInfo("estimation error (mean over time)", ""),
    "rel_error_mass": MetricInfo("relative error of m (final)", ""),
    "rel_error_length": MetricInfo("relative error of l (final)", ""),
    "coverage": _fraction("credible region covers theta*"),
    "final_radius": MetricInfo("final ambiguity radius", ""),
    "ambiguity_coverage": _fraction("ambiguity set holds theta* at every step"),
    "crlb_least": MetricInfo("CRLB std, least-informed direction", ""),
    "least_informed_mass": MetricInfo("least-informed direction: mass share", "", high=1.0),
    "solver_failures": MetricInfo("solver failures", "steps", kind="count"),
    "iterations_mean": MetricInfo("solver iterations per step", ""),
    "degenerate_steps": MetricInfo("degenerate filter steps", "steps", kind="count"),
    "misspecification_detected": _fraction("misspecification detected"),
    "detection_time": MetricInfo("time to detection", "s"),
    "act_time_median": MetricInfo("act time median", "s", timing=True),
    "act_time_p95": MetricInfo("act time p95", "s", timing=True),
    "act_time_max": MetricInfo("act time max", "s", timing=True),
    "solve_time_median": MetricInfo("reported solve time median", "s", timing=True),
}
#: Derived across agents in the report, not per episode.
ORACLE_RATIO = MetricInfo("cost / oracle's cost", "")
#: ``total_cost`` over the lowest ``total_cost`` of any agent of the run on the same
#: episode (>= 1; the oracle is local, so a learner can beat it in an episode).
BEST_RATIO = MetricInfo("cost / best agent's cost", "", low=1.0)
#: The metrics derived across agents, after the per-episode ones.
DERIVED = {"oracle_ratio": ORACLE_RATIO, "best_ratio": BEST_RATIO}


def metric_info(name: str) -> MetricInfo:
    """The :class:`MetricInfo` of a per-episode or a derived (:data:`DERIVED`) metric."""
    return DERIVED[name] if name in DERIVED else METRICS[name]


def within(q: np.ndarray, tolerance: float) -> np.ndarray:
    """Whether each angle ``q`` [rad] is within ``tolerance`` [rad] of pi (upright)."""
    return np.abs(np.asarray(q) - math.pi) < tolerance


def _held_to_end(ok: np.ndarray, window: int) -> bool:
    """Whether the last ``window`` entries of ``ok`` are all true (and there are that many)."""
    return len(ok) >= window and bool(np.all(ok[-window:]))


def estimation_errors(traj: Trajectory) -> np.ndarray:
    """``||theta_hat_k - theta*_k||_2`` for k = 1..T, shape ``(T,)``, against the true theta
    of each step (it changes with a ``param_schedule``); NaN without estimates."""
    return np.linalg.norm(traj.estimate - traj.theta_path, axis=-1)


def identifiability(traj: Trajectory, model: CartPoleModel) -> tuple[float, float]:
    """``(crlb_least, least_informed_mass)`` of the episode's transitions, each at the true
    theta it was simulated with (see the module docstring); NaN for a model without process
    noise."""
    from riskmpc.agents.estimation.fisher import FisherInformation

    if model.noise_std == 0.0 or len(traj.actions) == 0:
        return math.nan, math.nan
    info = FisherInformation(model, traj.theta_true)
    path = traj.theta_path
    for theta in np.unique(path, axis=0):  # one theta, or one per segment of a param_schedule
        at = np.all(path == theta, axis=1)
        info.update(traj.states[:-1][at], traj.actions[at], theta)
    return float(info.crlb_std[0]), float(abs(info.least_informed_direction[0]))


def unrun_cost(traj: Trajectory, model: CartPoleModel, max_steps: int) -> float:
    """The cost of the steps a terminated episode did not run: ``(max_steps - T)`` times
    the stage cost of its last state at zero force (0 for an episode that ran them all)."""
    missing = max_steps - len(traj.actions)
    if missing <= 0:
        return 0.0
    return missing * float(model.stage_cost(traj.states[-1], 0.0))


def episode_metrics(traj: Trajectory, dt: float, model: CartPoleModel | None = None,
                    max_steps: int | None = None) -> dict[str, float]:
    """All per-episode metrics of :data:`METRICS` (NaN where undefined); ``dt`` [s]; the
    identifiability metrics need the episode's ``model`` (NaN without it). An episode
    shorter than ``max_steps`` (its time limit; None: as long as it ran) was terminated:
    its cost counts the steps it did not run (:func:`unrun_cost`, needs ``model``)."""
    terminated = max_steps is not None and len(traj.actions) < max_steps
    unrun = (unrun_cost(traj, model, max_steps) if max_steps is not None and terminated
             and model is not None else 0.0)
    q = traj.states[1:, 2]
    early = max(1, round(EARLY_SECONDS / dt))
    settled = within(q, SUCCESS_TOLERANCE)
    up = within(q, UPRIGHT_TOLERANCE)
    # k_up: one past the last step outside the upright band (1-based step index)
    not_up = np.flatnonzero(~up)
    k_up = (int(not_up[-1]) + 2) if not_up.size else 1
    errors = estimation_errors(traj)
    final_est = traj.estimate[-1] if len(traj.estimate) else np.full(2, np.nan)
    rel = np.abs(final_est - traj.theta_final) / traj.theta_final
    flagged = traj.misspecified
    known = np.isfinite(flagged)
    first = np.flatnonzero(flagged[known] > 0.5)
    act = traj.act_time
    crlb, mass_share = identifiability(traj, model) if model is not None else (math.nan, math.nan)
    return {
        "total_cost": float(np.sum(traj.stage_costs)) + unrun,
        "safe": float(not terminated and not np.any(traj.track_violations > 0.5)),
        "terminated": float(terminated),
        "early_violations": float(np.sum((traj.violations[:early] > 0.5)
                                         | (traj.track_violations[:early] > 0.5))),
        "tracking_error": float(np.mean((q - math.pi) ** 2)),
        "estimation_error": (float(np.linalg.norm(traj.estimate - traj.theta_final, axis=-1)[-1])
                             if errors.size else math.nan),
        "violations": float(np.sum(traj.violations)),
        "track_violations": float(np.sum(traj.track_violations)),
        "max_cart_position": float(np.max(np.abs(traj.states[1:, 0]))),
        "success": float(not terminated and _held_to_end(settled, SUCCESS_WINDOW)),
        "upright": float(not terminated and _held_to_end(up, max(1, round(UPRIGHT_SECONDS / dt)))),
        "time_to_upright": dt * k_up if k_up <= len(q) else math.nan,
        "estimation_error_mean": _nanmean(errors),
        "rel_error_mass": float(rel[0]),
        "rel_error_length": float(rel[1]),
        "coverage": float(traj.covered),
        "final_radius": float(traj.radius[-1]) if traj.radius.size else math.nan,
        "ambiguity_coverage": _held_throughout(traj),
        "crlb_least": crlb,
        "least_informed_mass": mass_share,
        "solver_failures": _last_finite(traj.solver_failures),
        "iterations_mean": _nanmean(traj.iterations),
        "degenerate_steps": _nansum(traj.degenerate),
        "misspecification_detected": float(first.size > 0) if known.any() else math.nan,
        "detection_time": dt * (int(first[0]) + 1) if first.size else math.nan,
        "act_time_median": float(np.median(act)),
        "act_time_p95": float(np.percentile(act, 95)),
        "act_time_max": float(np.max(act)),
        "solve_time_median": _nanmedian(traj.solve_time),
    }


def _nanmean(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else math.nan


def _nansum(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.sum()) if finite.size else math.nan


def _nanmedian(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(np.median(finite)) if finite.size else math.nan


def _last_finite(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite[-1]) if finite.size else math.nan


def _held_throughout(traj: Trajectory) -> float:
    """1.0 / 0.0: the step's true theta in ``[ambiguity_low, ambiguity_high]`` at every step
    (under a ``param_schedule`` the new theta from its step on); NaN without a set."""
    low, high = traj.ambiguity_low, traj.ambiguity_high
    if low.size == 0 or np.all(np.isnan(low)):
        return math.nan
    theta = traj.theta_path
    return float(np.all((low <= theta) & (theta <= high)))
