"""The per-step record of one episode, as kept for the metrics and the plots."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: Diagnostics keys copied per step from ``agent.diagnostics()`` (NaN when missing).
VECTOR_DIAGNOSTICS = ("estimate", "estimate_low", "estimate_high", "ambiguity_low", "ambiguity_high")
SCALAR_DIAGNOSTICS = ("radius", "solve_time", "iterations", "solver_failures", "ess", "degenerate",
                      "misspecified")


@dataclass
class Trajectory:
    """One episode of T steps. Missing agent diagnostics are NaN.

    Attributes:
        states: ``(T+1, 4)`` x_0 .. x_T [m, m/s, rad, rad/s] (x_k+1 after the k-th action).
        actions: ``(T,)`` applied force u_k [N] (after the env's clipping).
        stage_costs: ``(T,)`` c(x_k, u_k) from the env's ``info["stage_cost"]``.
        violations: ``(T,)`` 1.0 where ``|q_{k+1}| > pi`` (``info["constraint_violation"]``).
        track_violations: ``(T,)`` 1.0 where the cart is off its track after step k
            (``info["track_violation"]``; always 0.0 on an unbounded track).
        estimate, estimate_low, estimate_high: ``(T, 2)`` theta estimate [kg, m] after
            step k and the bounding box of its credible region.
        ambiguity_low, ambiguity_high: ``(T, 2)`` the bounding box of the ambiguity set
            A_k the planner used at step k (NaN for agents without one).
        radius: ``(T,)`` ambiguity radius eps_k. solve_time: ``(T,)`` [s], agent-reported.
        iterations, solver_failures, ess, degenerate: ``(T,)`` agent-reported.
        misspecified: ``(T,)`` 1.0 once the agent's misspecification test has rejected
            (agent-reported; NaN for agents without the test).
        act_time, step_time: ``(T,)`` wall time of ``agent.act`` and ``env.step`` [s].
        theta_true: ``(2,)`` the episode's true (m [kg], l [m]) at its start.
        theta_final: ``(2,)`` the true theta at its end (differs with a ``param_schedule``).
        theta_path: ``(T, 2)`` the true theta in force during step k (constant unless the
            task has a ``param_schedule``).
        covered: ``()`` 1.0 / 0.0 whether the final credible region contains theta_final,
            NaN if the agent has none.
    """

    states: NDArray[np.float64]
    actions: NDArray[np.float64]
    stage_costs: NDArray[np.float64]
    violations: NDArray[np.float64]
    track_violations: NDArray[np.float64]
    estimate: NDArray[np.float64]
    estimate_low: NDArray[np.float64]
    estimate_high: NDArray[np.float64]
    ambiguity_low: NDArray[np.float64]
    ambiguity_high: NDArray[np.float64]
    radius: NDArray[np.float64]
    solve_time: NDArray[np.float64]
    iterations: NDArray[np.float64]
    solver_failures: NDArray[np.float64]
    ess: NDArray[np.float64]
    degenerate: NDArray[np.float64]
    misspecified: NDArray[np.float64]
    act_time: NDArray[np.float64]
    step_time: NDArray[np.float64]
    theta_true: NDArray[np.float64]
    theta_final: NDArray[np.float64]
    theta_path: NDArray[np.float64]
    covered: NDArray[np.float64]

    #: Arrays that hold wall-clock times: they differ between runs, nothing else may.
    TIMING = ("solve_time", "act_time", "step_time")

    def to_arrays(self) -> dict[str, NDArray[np.float64]]:
        """The fields by name (what the ``.npz`` file holds)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_arrays(cls, arrays: Any) -> Trajectory:
        """Inverse of :meth:`to_arrays` (a dict or an open ``.npz``). Fields missing from
        a file written before they existed are NaN (``theta_final``: ``theta_true``;
        ``theta_path``: ``theta_true`` at every step)."""
        names = set(arrays.files if hasattr(arrays, "files") else arrays)
        steps = len(np.asarray(arrays["actions"]))
        missing = {"theta_final": lambda: np.asarray(arrays["theta_true"]),
                   "theta_path": lambda: np.tile(np.asarray(arrays["theta_true"]), (steps, 1)),
                   **{k: lambda: np.full(steps, np.nan)
                      for k in ("track_violations", *SCALAR_DIAGNOSTICS)}}
        return cls(**{f.name: np.asarray(arrays[f.name]) if f.name in names
                      else missing.get(f.name, lambda: np.full((steps, 2), np.nan))()
                      for f in fields(cls)})


class TrajectoryRecorder:
    """Collects one episode step by step; :meth:`finish` returns the :class:`Trajectory`."""

    def __init__(self, x0: NDArray[np.float64], theta_true: NDArray[np.float64]) -> None:
        self._states = [np.array(x0, dtype=float)]
        self._theta = np.asarray(theta_true, dtype=float)
        self._rows: dict[str, list[Any]] = {k: [] for k in (
            "actions", "stage_costs", "violations", "track_violations", "act_time", "step_time",
            "theta_path", *VECTOR_DIAGNOSTICS, *SCALAR_DIAGNOSTICS)}

    def add(self, *, state: NDArray[np.float64], info: dict[str, Any],
            diagnostics: Mapping[str, Any], act_time: float, step_time: float,
            theta: NDArray[np.float64] | None = None) -> None:
        """Record step k: the new state x_{k+1}, the env's info, the agent's diagnostics
        and ``theta (2,)``, the true theta the step was simulated with (None: the one the
        episode started with)."""
        self._states.append(np.array(state, dtype=float))  # a copy: agents may reuse arrays
        rows = self._rows
        rows["actions"].append(float(info["applied_force"]))
        rows["stage_costs"].append(float(info["stage_cost"]))
        rows["violations"].append(float(bool(info["constraint_violation"])))
        rows["track_violations"].append(float(bool(info.get("track_violation", False))))
        rows["act_time"].append(act_time)
        rows["step_time"].append(step_time)
        rows["theta_path"].append(self._theta if theta is None else np.asarray(theta, dtype=float))
        for key in VECTOR_DIAGNOSTICS:
            rows[key].append(_vector(diagnostics.get(key)))
        for key in SCALAR_DIAGNOSTICS:
            rows[key].append(_scalar(diagnostics.get(key)))

    def finish(self, covered: bool | None,
               theta_final: NDArray[np.float64] | None = None) -> Trajectory:
        """The recorded episode; ``covered``: whether the final credible region holds
        theta* (None: the agent has no region); ``theta_final``: the true theta at the
        end (None: the one it started with)."""
        arrays = {k: np.array(v, dtype=float) for k, v in self._rows.items()}
        for key in ("theta_path", *VECTOR_DIAGNOSTICS):
            arrays[key] = arrays[key].reshape(-1, 2)
        final = self._theta if theta_final is None else np.asarray(theta_final, dtype=float)
        return Trajectory(states=np.array(self._states), theta_true=self._theta, theta_final=final,
                          covered=np.array(np.nan if covered is None else float(covered)),
                          **arrays)


_NO_VECTOR = (math.nan, math.nan)


def _vector(value: Any) -> tuple[float, float] | list[float]:
    """Two floats (a copy: agents may reuse arrays), NaN if missing or malformed."""
    if type(value) is np.ndarray and value.shape == (2,) and value.dtype.kind == "f":
        return value.tolist()  # the common case: a float (2,) array, converted directly
    if value is None:
        return _NO_VECTOR
    try:
        return np.array(value, dtype=float).reshape(2).tolist()
    except (TypeError, ValueError):
        return _NO_VECTOR


def _scalar(value: Any) -> float:
    if value is None:
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan
