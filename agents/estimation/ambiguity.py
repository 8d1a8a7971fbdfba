"""The forward-shrinking ambiguity set ``A_k`` of the paper (Section 6.2, eq. (14)).

``A_k = C_k`` if ``C_k`` lies inside ``A_{k-1}``, else ``A_{k-1}``, where ``C_k`` is the
level-``l`` credible region of the posterior at step k and ``A_{-1}`` is the prior support
(when ``support`` is given; else the first region is accepted). Its radius
``eps_k = diameter(A_k) / 2`` is therefore non-increasing.

These regions are built from particles and can never reach the support's boundary, so a
theta* near a corner is lost at once; the set that keeps theta* at every step at once with
probability ``>= l`` is the risk-averse agent's default, the confidence sequence of
:class:`~riskmpc.agents.estimation.GridPosterior`.

The paper's rule (``rule="paper"``, the default) stalls whenever ``C_k`` sticks out of
``A_{k-1}`` even slightly, and for good once ``A_{k-1}`` has missed theta* (which a
level-0.9 region does now and then; the first region, from one transition of the hanging
pole, is a thin band in l across all of m). ``rule="intersect"`` keeps the nesting
``A_k <= A_{k-1}`` but takes ``A_k = C_k restricted to A_{k-1}`` when ``C_k`` is not inside
(``A_{k-1}`` if that is empty), so the set keeps shrinking with the posterior.

Measured (40 episodes, theta* = (0.2, 0.5), forces uniform in [-5, 5] N, 100 steps, level
0.9, ETI): eps_100 < 5 % of the prior diagonal in 31 episodes with "paper", 39 with
"intersect"; A_100 still holds theta* in 24 and 16 (once a nested set has lost theta* it
never regains it, and each C_k misses it with probability ~0.1).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskmpc.agents.estimation.regions import (
    DEFAULT_LEVEL,
    REGION_KINDS,
    BoxRegion,
    CredibleRegion,
    check_level,
    credible_region,
)

SHRINKING_RULES = ("paper", "intersect")
#: every rule of the risk-averse agent: eq. 14 on particles, or the grid confidence sequence
AMBIGUITY_RULES = (*SHRINKING_RULES, "confidence-sequence")


class AmbiguitySet:
    """``A_k`` built from successive posteriors (paper eq. (14)).

    Args:
        level: credible level ``l`` of the candidate regions ``C_k`` (paper: 0.9).
        kind: ``"eti"`` or ``"hpd"`` (see :func:`credible_region`).
        n_scenarios: how many representative points :meth:`scenarios` returns at most.
        support: ``(low (2,), high (2,))`` the prior box, passed to :func:`credible_region`.
        rule: ``"paper"`` (eq. (14) as written) or ``"intersect"`` (see the module docstring).
    """

    def __init__(self, level: float = DEFAULT_LEVEL, kind: str = "eti", n_scenarios: int = 9, *,
                 support: tuple[ArrayLike, ArrayLike] | None = None,
                 rule: str = "paper") -> None:
        if rule not in SHRINKING_RULES:
            raise ValueError(f"unknown shrinking rule {rule!r}; choose one of {SHRINKING_RULES}")
        check_level(level)
        if kind not in REGION_KINDS:
            raise ValueError(f"unknown credible-region kind {kind!r}; choose one of {REGION_KINDS}")
        if int(n_scenarios) != n_scenarios or n_scenarios < 1:
            raise ValueError(f"n_scenarios must be a positive integer, got {n_scenarios!r}")
        self.level, self.kind, self.n_scenarios = float(level), kind, int(n_scenarios)
        self.support, self.rule = support, rule
        self.reset()

    def reset(self) -> None:
        """Forget every region: the next :meth:`update` is step ``k = 0``."""
        self._region: CredibleRegion | None = (
            None if self.support is None else BoxRegion(*self.support))  # A_0 = the support
        self._scenarios: tuple[CredibleRegion | None, NDArray[np.float64] | None] = (None, None)
        self.candidate: CredibleRegion | None = None
        self.accepted = False
        self.n_updates = 0
        self.n_accepted = 0

    def update(self, particles: ArrayLike, weights: ArrayLike) -> CredibleRegion:
        """Build ``C_k`` from the cloud and apply eq. (14); returns ``A_k``.

        ``candidate`` keeps ``C_k`` and ``accepted`` whether ``A_k`` changed.
        """
        candidate = credible_region(particles, weights, self.level, self.kind,
                                    support=self.support)
        previous = self._region
        new: CredibleRegion | None = candidate
        self.accepted = previous is None or candidate.is_subset_of(previous)
        if previous is not None and not self.accepted and self.rule == "intersect":
            new = candidate.restricted_to(previous)
            self.accepted = new is not None
        if self.accepted:
            self._region = new
            self.n_accepted += 1
        self.candidate = candidate
        self.n_updates += 1
        return self.region

    @property
    def region(self) -> CredibleRegion:
        """``A_k``; raises before the first :meth:`update`."""
        if self._region is None:
            raise ValueError("the ambiguity set is empty: call update(particles, weights) first")
        return self._region

    @property
    def radius(self) -> float:
        """``eps_k = sup ||t1 - t2||_2 / 2`` over ``A_k``."""
        return self.region.radius

    def scenarios(self) -> NDArray[np.float64]:
        """At most ``n_scenarios`` points ``(S, 2)`` of ``A_k`` for the MPC's inner sup
        (read-only; computed once per set, which often stays the same for many steps)."""
        region = self.region
        cached, points = self._scenarios
        if cached is not region or points is None:
            points = np.array(region.scenarios(self.n_scenarios), dtype=float)
            points.flags.writeable = False
            self._scenarios = (region, points)
        return points
