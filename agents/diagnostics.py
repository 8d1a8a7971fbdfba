"""The agent-harness contract beyond ``reset`` / ``act``: an agent class's traits and the
diagnostics schema.

:class:`AgentTraits` is what the harness must know about an agent *class* before it
builds one: whether it is given the true theta (the oracle) and whether a preset's
``agents = "all"`` leaves it out (a benchmark peer). :class:`Diagnostics` lists every key
the harness reads from ``agent.diagnostics()``, with its type and units: all keys are
optional (an agent reports what it has; a missing key is NaN in the trajectory), and an
agent may add keys of its own (they are not recorded). :class:`Region` is what the
``credible_region`` and ``ambiguity_set`` values must offer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class AgentTraits:
    """What the harness reads from an agent class (its ``traits`` attribute).

    Attributes:
        requires_true_params: the harness builds the agent with ``params=(m, l)``, the
            episode's true theta [kg, m] (the oracle: a reference, never a baseline; the
            report marks its episodes).
        benchmark_peer: another implementation of an existing agent kept for speed
            comparisons (the CasADi/IPOPT peer): a preset's ``agents = "all"`` leaves it
            out; naming it runs it.
    """

    requires_true_params: bool = False
    benchmark_peer: bool = False

    def __post_init__(self) -> None:
        for name in ("requires_true_params", "benchmark_peer"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"AgentTraits.{name} must be True or False, "
                                f"got {getattr(self, name)!r}")


class Region(Protocol):
    """A set of theta = (m, l) [kg, m], as diagnostics report it."""

    def contains(self, theta: ArrayLike) -> NDArray[np.bool_] | bool:
        """Whether each ``theta (..., 2)`` lies in the set; shape ``(...)``."""

    def bounding_box(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Smallest axis-aligned box ``(low (2,), high (2,))`` [kg, m] holding the set."""

    @property
    def radius(self) -> float:
        """Half the set's diameter (the paper's eps, Section 6.2), in theta's mixed units."""


class Diagnostics(TypedDict, total=False):
    """What ``agent.diagnostics()`` may report after each ``act`` (every key optional).

    Recorded per step in the trajectory (see ``riskmpc.evaluation.results.trajectory``):
    ``estimate``, ``estimate_low``, ``estimate_high``, ``ambiguity_low``,
    ``ambiguity_high``, ``radius``, ``solve_time``, ``iterations``, ``solver_failures``,
    ``ess``, ``degenerate``, ``misspecified``. Read once, after the last step:
    ``credible_region`` (its ``contains(theta)`` at the final true theta is the episode's
    coverage) and the presence of ``ambiguity_set`` (then ``radius`` is an ambiguity
    radius and the report draws it).

    Keys:
        estimate: ``(2,)`` point estimate of theta [kg, m] (posterior mean).
        estimate_low, estimate_high: ``(2,)`` [kg, m] bounding box of ``credible_region``.
        credible_region: the estimator's current credible region (a :class:`Region`).
        ambiguity_set: the set the planner hedges over (A_k of the paper, eq. 14), if any.
        ambiguity_low, ambiguity_high: ``(2,)`` [kg, m] bounding box of ``ambiguity_set``.
        radius: eps_k = half the diameter of the set the planner used, in theta's units.
        solve_time: time of the planner's solve in this step [s].
        step_time: time of the whole ``act`` inside the agent [s] (filter + set + solve).
        iterations, evaluations: solver iterations and cost evaluations in this step.
        solver_failures: solves that failed so far in the episode (cumulative count).
        plan_value, warm_value: planning cost of the returned plan and of the warm start
            (paper eq. 20: ``plan_value <= warm_value``), in cost units.
        mode: ``"swing"`` or ``"catch"`` (which planner settings ran).
        n_scenarios: parameter scenarios planned over in this step.
        plan: ``(N,)`` [N] the force plan solved in this step (its first force is applied).
        scenarios: ``(S, 2)`` [kg, m] the parameter scenarios it was planned over.
        ess: effective sample size of the particle filter after this step [particles].
        degenerate: the filter's weights collapsed in this step (it reset them).
        misspecified: the misspecification test has rejected the model at some step so far
            (no theta of the estimators' support explains the data).
        misspecification_step: the first such step (counted in transitions), else None.
        recoveries: how often the agent widened its support or forgot transitions since.
        support_low, support_high: ``(2,)`` [kg, m] the estimators' current support box
            (the prior box until a recovery widens it).

    Agent-specific (not recorded): ``selected_energy_weight`` (the oracle's chosen
    swing-up energy weight), ``policy_path`` and ``deterministic`` (the SAC agent's).
    """

    estimate: NDArray[np.float64]
    estimate_low: NDArray[np.float64]
    estimate_high: NDArray[np.float64]
    credible_region: Region
    ambiguity_set: Region
    ambiguity_low: NDArray[np.float64]
    ambiguity_high: NDArray[np.float64]
    radius: float
    solve_time: float
    step_time: float
    iterations: int
    evaluations: int
    solver_failures: int
    plan_value: float
    warm_value: float
    mode: Literal["swing", "catch"]
    n_scenarios: int
    plan: NDArray[np.float64]
    scenarios: NDArray[np.float64]
    ess: float
    degenerate: bool
    misspecified: bool
    misspecification_step: int | None
    recoveries: int
    support_low: NDArray[np.float64]
    support_high: NDArray[np.float64]
    selected_energy_weight: float | None
    policy_path: str
    deterministic: bool
