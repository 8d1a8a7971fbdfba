"""The rows of ``sweep.csv``: what the sweep's tables and its maps are made of (one home
for both :mod:`~riskmpc.evaluation.studies.sweep_report` and
:mod:`~riskmpc.evaluation.studies.sweep_plots`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from riskmpc.evaluation.analysis.statistics import ALPHA, MIN_PAIRS

#: Mapped per agent (oracle_ratio only when an oracle ran).
MAP_METRICS = ("success", "safe", "total_cost", "oracle_ratio")
#: In sweep.csv as well.
CSV_METRICS = MAP_METRICS + ("tracking_error", "violations", "early_violations", "terminated",
                             "estimation_error", "upright", "ambiguity_coverage")
#: Learner minus reference, with the paired test.
DIFFERENCE_METRICS = ("total_cost", "safe", "success")
COLUMNS = ("row", "agent", "metric", "n", "mean", "ci_low", "ci_high", "p", "p_holm",
           "significant", "nonzero", "underpowered")


@dataclass(frozen=True)
class Row:
    """One line of ``sweep.csv`` (``kind`` ``mean`` or ``difference``)."""

    cell: str
    values: dict[str, Any]
    in_prior: bool
    kind: str
    agent: str
    metric: str
    n: int
    mean: float
    ci_low: float
    ci_high: float
    p: float | None = None
    p_holm: float | None = None
    nonzero: int | None = None

    @property
    def significant(self) -> bool | None:
        """Holm-adjusted p < 0.05 (None when the test was not run)."""
        return None if self.p_holm is None else self.p_holm < ALPHA

    @property
    def underpowered(self) -> bool | None:
        """A difference row with too few non-zero paired differences for the two-sided
        paired test to reach p < 0.05 at all (fewer than
        :data:`~riskmpc.evaluation.analysis.statistics.MIN_PAIRS`: with n of one sign the exact
        test's p is 2 / 2^n); None for a mean."""
        return None if self.nonzero is None else self.nonzero < MIN_PAIRS


