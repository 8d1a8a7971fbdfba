"""The estimation collaborator of an MPC agent: filter, exact set, test and recovery.

An MPC agent plans; what it knows of theta it asks of its :class:`Estimator` (the way
do-mpc wires an estimator to a controller). One :meth:`Estimator.step` per control step
assimilates the last transition into

- the particle filter (paper Algorithm 1, lines 5-8) over the estimators' support (the
  prior box, or the box a recovery widened it to);
- optionally the ambiguity set A_k: the time-uniform confidence sequence on the exact grid
  likelihood (:class:`~riskmpc.agents.estimation.GridPosterior`) or paper eq. 14 on the
  filter's credible regions (:class:`~riskmpc.agents.estimation.AmbiguitySet`);
- optionally the misspecification test
  (:class:`~riskmpc.agents.estimation.MisspecificationTest`) and its recovery: when the
  data reject every theta of the support, widen the support to what explains them (a truth
  outside the prior) or forget the transitions before the most likely parameter change,
  and restart every estimator on the new support from the kept transitions.

Its settings are three config sections (:class:`FilterConfig`, :class:`MisspecificationConfig`,
:class:`AmbiguityConfig`) that an agent's ``Config`` inherits as it needs them.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from numpy.typing import NDArray

from riskmpc.agents.config import ConfigSection, check, check_choice, check_int, check_number
from riskmpc.agents.diagnostics import Diagnostics
from riskmpc.agents.estimation.ambiguity import AMBIGUITY_RULES, AmbiguitySet
from riskmpc.agents.estimation.grid import DEFAULT_COVERAGE, GridPosterior
from riskmpc.agents.estimation.misspecification import MisspecificationTest
from riskmpc.agents.estimation.particle_filter import FilterStep, ParticleFilter
from riskmpc.agents.estimation.regions import (
    DEFAULT_LEVEL,
    REGION_KINDS,
    BoxRegion,
    CredibleRegion,
)
from riskmpc.envs.model import CartPoleModel

MISSPECIFICATION = ("recover", "detect", "off")
#: a widened support reaches this factor beyond the thetas that explain the data
SUPPORT_PAD = 1.2
#: the cap on ``n_particles``: a worker's memory and step time grow linearly with the
#: particles (docs/performance.md: their size at the cap)
MAX_PARTICLES = 1_000_000


@dataclasses.dataclass(frozen=True)
class FilterConfig(ConfigSection):
    """The particle filter and its credible regions.

    Attributes:
        n_particles: particle-filter size (paper: 1000).
        resample_ess: resample the particles when their ESS falls below this share of
            ``n_particles``; 1 = every step (the paper).
        region: "eti" or "hpd" credible regions.
        credible_level: the credible level of the filter's regions (paper: 0.9), and of
            the candidate regions C_k of paper eq. 14 (``rule`` "paper" / "intersect").
    """

    n_particles: int = 1000
    resample_ess: float = 0.5
    region: str = "eti"
    credible_level: float = DEFAULT_LEVEL

    def __post_init__(self) -> None:
        super().__post_init__()
        check_int(self, "n_particles", 2, MAX_PARTICLES)
        check_number(self, "resample_ess", 0.0, 1.0, open_low=True)
        check_choice(self, "region", REGION_KINDS)
        check_number(self, "credible_level", 0.0, 1.0, open_low=True, open_high=True)


@dataclasses.dataclass(frozen=True)
class MisspecificationConfig(ConfigSection):
    """The misspecification test and its recovery (for agents that plan with what they learn).

    Attributes:
        misspecification: "recover" (test, then widen the support or forget, see
            :meth:`Estimator.step`), "detect" (test and report only) or "off".
        misspecification_alpha: the test's false-alarm probability per episode (per
            segment after a recovery).
        forget_window: how far back a parameter change is looked for when forgetting: the
            transitions after the most likely change among the last ``forget_window`` are kept.
        search_factor: recovery looks for a theta in the support box scaled by this factor
            outwards (``[low / f, high * f]``).
    """

    misspecification: str = "recover"
    misspecification_alpha: float = 0.01
    forget_window: int = 20
    search_factor: float = 10.0

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choice(self, "misspecification", MISSPECIFICATION)
        check(isinstance(self.misspecification_alpha, float)
              and 0.0 < self.misspecification_alpha < 1.0,
              f"misspecification_alpha must lie in (0, 1), got {self.misspecification_alpha!r}")
        check_int(self, "forget_window")
        check_number(self, "search_factor", 1.0)


@dataclasses.dataclass(frozen=True)
class AmbiguityConfig(ConfigSection):
    """The ambiguity set A_k (A_0 = the support for every rule).

    Attributes:
        rule: "confidence-sequence" (the time-uniform set on the exact grid likelihood,
            which holds theta* at every step at once with probability >= ``coverage``),
            "paper" (eq. 14 on the filter's level-``credible_level`` regions) or
            "intersect" (eq. 14, restricting a C_k that sticks out of A_{k-1} to it).
        coverage: the confidence sequence's promise ``P(theta* in A_k for all k) >= coverage``
            (Ville's inequality); unused by the eq. 14 rules.
        grid_nodes: nodes per axis of the confidence sequence's grid (odd, >= 9).
    """

    rule: str = "confidence-sequence"
    coverage: float = DEFAULT_COVERAGE
    grid_nodes: int = 33

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choice(self, "rule", AMBIGUITY_RULES)
        check_number(self, "coverage", 0.0, 1.0, open_low=True, open_high=True)
        check_int(self, "grid_nodes", 9)
        check(self.grid_nodes % 2 == 1, f"grid_nodes must be odd, got {self.grid_nodes!r}")


class Estimator:
    """What an MPC agent knows of theta, updated once per control step.

    Args:
        model: the public model (the prior box is the first support).
        config: the agent's config: a :class:`FilterConfig`, and a
            :class:`MisspecificationConfig` and an :class:`AmbiguityConfig` when the
            corresponding part is wanted.
        test: run the misspecification test (agents that plan with what they learn).
        ambiguity: keep the ambiguity set A_k.
    """

    def __init__(self, model: CartPoleModel, config: Any, *, test: bool, ambiguity: bool) -> None:
        self.model, self.config = model, config
        self.wants_test = test and config.misspecification != "off"
        self.wants_ambiguity = ambiguity

    # --- lifecycle ---------------------------------------------------------------------
    def reset(self, rng: np.random.Generator) -> None:
        """A new episode: the support is the prior box, no transition seen; ``rng`` is the
        agent's generator (the filter draws from it)."""
        self.rng = rng
        self.support = self.model
        self.filter = self._new_filter()
        self.filter_step: FilterStep | None = None
        self.test = (MisspecificationTest(self.model, alpha=self.config.misspecification_alpha)
                     if self.wants_test else None)
        self.detected_at: int | None = None
        self.n_seen = self.recoveries = 0
        self._new_ambiguity()

    def _new_filter(self) -> ParticleFilter:
        ess = self.config.resample_ess
        return ParticleFilter(self.support, self.config.n_particles, rng=self.rng,
                              ess_threshold=None if ess >= 1.0 else float(ess))

    def _new_ambiguity(self) -> None:
        """A_0 = the support (the prior box, or the box a recovery widened it to)."""
        self.grid: GridPosterior | None = None
        self.shrinking: AmbiguitySet | None = None
        if not self.wants_ambiguity:
            return
        c, support = self.config, self.support
        if c.rule == "confidence-sequence":
            self.grid = GridPosterior(support, coverage=c.coverage, n_nodes=c.grid_nodes)
        else:
            self.shrinking = AmbiguitySet(c.credible_level, c.region, rule=c.rule,
                                          support=(support.prior_low, support.prior_high))

    # --- one control step --------------------------------------------------------------
    def step(self, transition: tuple[NDArray[np.float64], float, NDArray[np.float64]] | None) -> None:
        """Assimilate ``transition = (x_prev (4,), u_prev [N], x (4,))`` (None at an
        episode's first step) into the filter, the grid and the test (recovering on a
        rejection); then eq. 14's set from the filter's region."""
        if transition is not None:
            x_prev, u_prev, x = transition
            self.filter_step = self.filter.update(x_prev, u_prev, x)
            if self.grid is not None:
                self.grid.update(x_prev, u_prev, x)
            if self.test is not None:
                self._check(x_prev, u_prev, x)
        if self.shrinking is not None:
            self.shrinking.update(self.filter.particles, self.filter.weights)

    def _check(self, x_prev: NDArray[np.float64], u_prev: float, x: NDArray[np.float64]) -> None:
        """Add the transition to the test; on a rejection note the step and recover."""
        test = self.test
        assert test is not None, "called only with the test on"
        test.add(x_prev, u_prev, x)
        self.n_seen += 1
        if not test.rejects(self.filter.mean(), self.support.prior_low, self.support.prior_high):
            return
        if self.detected_at is None:
            self.detected_at = self.n_seen
        if self.config.misspecification == "recover":
            self._recover(test)

    def _recover(self, test: MisspecificationTest) -> None:
        """The test rejected every theta of the support. If some theta of the support
        scaled by ``search_factor`` explains all stored transitions (a truth outside the
        prior), widen the support to cover every theta there that the test does not
        reject; if none does, the parameters changed: forget the transitions before the
        most likely change among the last ``forget_window`` (and widen to what explains
        the rest, if needed). Every estimator restarts on the new support from the kept
        transitions.

        What the ambiguity set's guarantee becomes: Ville's bound holds for a prior fixed
        before the data it is applied to. The new support was chosen *from* the replayed
        transitions, so ``P(theta* in A_k for all k) >= coverage`` is no longer proven after
        a recovery; it holds again, for the transitions that follow, with respect to the
        new support taken as the prior given the past. The report's ``ambiguity_coverage``
        measures it."""
        c = self.config
        low = self.support.prior_low / c.search_factor
        high = self.support.prior_high * c.search_factor
        box = test.consistent_box(low, high)
        if box is None:
            test.reset(test.transitions[-test.change_point(low, high, c.forget_window):])
            box = test.consistent_box(low, high)
        if box is not None:
            lo = np.minimum(self.support.prior_low, box[0] / SUPPORT_PAD)
            hi = np.maximum(self.support.prior_high, box[1] * SUPPORT_PAD)
            if np.any(lo < self.support.prior_low) or np.any(hi > self.support.prior_high):
                self.support = dataclasses.replace(self.model, mass_bounds=(lo[0], hi[0]),
                                                   length_bounds=(lo[1], hi[1]))
        self.recoveries += 1
        self.filter = self._new_filter()
        for row in test.transitions:
            self.filter_step = self.filter.update(row[:4], float(row[4]), row[5:])
        self._new_ambiguity()  # eq. 14's set is updated from the new filter at the step's end
        if self.grid is not None:
            for row in test.transitions:
                self.grid.update(row[:4], float(row[4]), row[5:])

    # --- what the planner asks ---------------------------------------------------------
    @property
    def widened(self) -> bool:
        """Whether a recovery has widened the support beyond the prior box."""
        return self.support is not self.model

    def mean(self) -> NDArray[np.float64]:
        """The posterior mean ``(2,)`` [kg, m] (the particle filter's)."""
        return self.filter.mean()

    def sample(self, n: int) -> NDArray[np.float64]:
        """``n`` posterior draws ``(n, 2)`` [kg, m], from the agent's generator."""
        return np.asarray(self.filter.sample(n, self.rng), dtype=float)

    def credible_region(self) -> CredibleRegion:
        """The filter's level-``credible_level`` region."""
        return self.filter.credible_region(self.config.credible_level, self.config.region)

    def ambiguity_region(self) -> CredibleRegion:
        """A_k as the planner uses it (a :class:`BoxRegion` for the confidence sequence)."""
        if self.grid is not None:
            return self.grid.ambiguity_box()
        assert self.shrinking is not None, "built with ambiguity=True"
        return self.shrinking.region

    def support_radius(self) -> float:
        """eps_0: the radius of the support box (the prior's, or the widened one)."""
        return BoxRegion(self.support.prior_low, self.support.prior_high).radius

    def diagnostics(self) -> Diagnostics:
        """estimate, credible_region (the ambiguity set's candidate C_k under eq. 14),
        estimate_low/high, radius (of A_k with an ambiguity set, else of the credible
        region), ess, degenerate, and with the test misspecified, misspecification_step,
        recoveries, support_low/high; with an ambiguity set also ambiguity_set,
        ambiguity_low/high (keys of :class:`~riskmpc.agents.diagnostics.Diagnostics`)."""
        out: Diagnostics = {"estimate": self.filter.mean()}
        if self.wants_ambiguity:
            region = self.ambiguity_region()
            candidate = (self.shrinking.candidate or region) if self.shrinking is not None \
                else self.credible_region()
            low, high = region.bounding_box()
            out.update({"credible_region": candidate, "radius": float(region.radius),
                        "ambiguity_set": region, "ambiguity_low": np.asarray(low, dtype=float),
                        "ambiguity_high": np.asarray(high, dtype=float)})
        else:
            region = self.credible_region()
            out.update({"credible_region": region, "radius": float(region.radius)})
        low, high = out["credible_region"].bounding_box()
        out["estimate_low"], out["estimate_high"] = np.asarray(low), np.asarray(high)
        if self.filter_step is not None:
            out["ess"] = float(self.filter_step.ess)
            out["degenerate"] = bool(self.filter_step.degenerate)
        if self.test is not None:
            out.update({"misspecified": self.detected_at is not None,
                        "misspecification_step": self.detected_at, "recoveries": self.recoveries,
                        "support_low": self.support.prior_low, "support_high": self.support.prior_high})
        return out
