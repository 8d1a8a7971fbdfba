"""The paper's Section 7 claims, each tested on the run's paired episodes, with a verdict.

The paper compares four controllers: ``nominal``, ``tube``, ``stochastic`` and
``risk-averse``; the claims are about these four only (other agents of the run do not
enter). Each claim is a list of :class:`Comparison` s between two agents on one metric,
always on the episodes both finished ok (``n`` is shown):

- ``"less"`` / ``"greater"``: agent ``a``'s values are lower / higher than ``b``'s.
  Tested by the paired Wilcoxon signed-rank test of d = a - b, one-sided in the claimed
  direction (``p``) and, to be able to refute, one-sided in the opposite direction
  (``p_opposite``). Effect: median of d with its distribution-free 95% interval.
- ``"spread"``: ``a``'s values vary more than ``b``'s: one-sided paired spread tests
  (:func:`~riskmpc.evaluation.analysis.statistics.spread_greater_paired`) in both directions.
- ``"comparable"``: an equivalence check: the 95% interval of the median paired
  difference lies within +-:data:`EQUIVALENCE_MARGIN` of the median of both agents'
  values (``equivalent``), or wholly outside that margin (``beyond_margin``); the
  two-sided paired Wilcoxon p (``p``) is shown beside it but does not decide (a
  difference can be significant and still far inside the margin).

Every p-value enters one family with the report's other tests and is Holm-adjusted there
(:func:`riskmpc.evaluation.analysis.statistics.holm`); "significant" means Holm-adjusted p <
:data:`~riskmpc.evaluation.analysis.statistics.ALPHA` (0.05). The verdict of a claim
(:func:`verdict`):

- **not testable**: an agent of the claim is not in the run (no ok episode), or some
  comparison could not be tested (fewer than 6 common episodes). Values identical on
  every episode count as p = 1 in both directions (no difference).
- directional claims (every comparison ``less``/``greater``/``spread``):
  **refuted** if some comparison is significant in the opposite direction;
  **reproduced** if every comparison is significant in the claimed direction;
  **not significant** otherwise.
- ``comparable`` claims (equivalence decides): **reproduced** if every equivalence check
  holds; **refuted** if some comparison's interval lies wholly beyond the margin (a
  difference larger than the margin is shown); **not significant** (neither shown)
  otherwise.

**Stability** (:func:`stability`): the verdict is recomputed on :data:`RESAMPLES` bootstrap
resamples of the common episodes (paired: one draw of episode indices for every agent;
Holm over the claims' own p-values in each resample, with the seed :data:`STABILITY_SEED`;
the resamples use the signed-rank test's normal approximation: a resample repeats
episodes, and its ties would send SciPy to a slow permutation).
A claim whose verdict is "reproduced" or "refuted" but holds in fewer than
:data:`STABLE_SHARE` of the resamples is reported as **fragile**, with the share: a verdict
that the last bits of a run (another CPU, another BLAS) can flip.

So "risk-averse has the lowest total cost" is reproduced when risk-averse's paired cost
is significantly lower than each of nominal's, tube's and stochastic's, and refuted when
one of them is significantly lower than risk-averse's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from riskmpc.evaluation.analysis.statistics import (
    ALPHA,
    MIN_PAIRS,
    NO_INTERVAL,
    TestResult,
    holm,
    median_interval,
    signed_rank,
    spread_greater_paired,
)
from riskmpc.evaluation.analysis.summary import Values, paired

EQUIVALENCE_MARGIN = 0.10  # relative to the median of both agents' values
RESAMPLES = 200            # bootstrap resamples of a verdict's stability
STABILITY_SEED = 0
STABLE_SHARE = 0.95        # a verdict holding in fewer resamples is fragile
RA, NOMINAL, TUBE, STOCHASTIC = "risk-averse", "nominal", "tube", "stochastic"
PAPER_AGENTS = (NOMINAL, TUBE, STOCHASTIC, RA)
OPPOSITE = {"less": "greater", "greater": "less"}


@dataclass(frozen=True)
class Comparison:
    """One tested relation ``a <kind> b`` on ``metric`` over ``n`` common episodes.

    ``effect`` is median(a - b) (``spread``: std(a) - std(b)) with the 95% interval
    ``ci_low..ci_high`` (NaN where none); ``p``: claimed direction (two-sided for
    ``comparable``), ``p_opposite``: the opposite direction (None for ``comparable``);
    ``p_holm``/``p_opposite_holm``: Holm-adjusted over the report's family; ``note``:
    why a test did not run.
    """

    kind: str
    metric: str
    a: str
    b: str
    n: int = 0
    effect: float = math.nan
    ci_low: float = math.nan
    ci_high: float = math.nan
    p: float | None = None
    p_opposite: float | None = None
    p_holm: float | None = None
    p_opposite_holm: float | None = None
    equivalent: bool = False
    beyond_margin: bool = False
    note: str = ""


@dataclass(frozen=True)
class Claim:
    """A claim of the paper's Section 7 (``text``: its words) and the comparisons that
    test it."""

    key: str
    text: str
    comparisons: tuple[Comparison, ...]


def _all(kind: str, metric: str, a: str, others: tuple[str, ...]) -> tuple[Comparison, ...]:
    return tuple(Comparison(kind, metric, a, b) for b in others)


CLAIMS: tuple[Claim, ...] = (
    Claim("1", "Risk-averse MPC achieves the lowest total cost",
          _all("less", "total_cost", RA, (NOMINAL, TUBE, STOCHASTIC))),
    Claim("2", "Risk-averse MPC achieves the lowest tracking error",
          _all("less", "tracking_error", RA, (NOMINAL, TUBE, STOCHASTIC))),
    Claim("3", "Tube MPC exhibits the highest cost and worst tracking",
          _all("greater", "total_cost", TUBE, (RA, NOMINAL, STOCHASTIC))
          + _all("greater", "tracking_error", TUBE, (RA, NOMINAL, STOCHASTIC))),
    Claim("4a", "Nominal and Stochastic MPC perform comparably in terms of cost and tracking",
          (Comparison("comparable", "total_cost", NOMINAL, STOCHASTIC),
           Comparison("comparable", "tracking_error", NOMINAL, STOCHASTIC))),
    Claim("4b", "Nominal and Stochastic MPC have a higher variance (than risk-averse MPC)",
          tuple(Comparison("spread", m, a, RA) for m in ("total_cost", "tracking_error")
                for a in (NOMINAL, STOCHASTIC))),
    Claim("5", "Tube MPC results in significantly larger estimation errors",
          _all("greater", "estimation_error", TUBE, (RA, NOMINAL, STOCHASTIC))),
    Claim("6", "Tube MPC yields the fewest angle constraint violations",
          _all("less", "violations", TUBE, (RA, NOMINAL, STOCHASTIC))),
    Claim("7", "Risk-averse MPC reduces constraint violations compared to Nominal and "
               "Stochastic MPC", _all("less", "violations", RA, (NOMINAL, STOCHASTIC))),
)


def check_comparison(values: Values, c: Comparison, method: str = "auto") -> Comparison:
    """``c`` with its n, effect, interval and raw p-values on ``values``' common episodes
    (an agent missing from ``values`` gives n = 0 and a note)."""
    missing = [x for x in (c.a, c.b) if x not in values or not values[x]["total_cost"]]
    if missing:
        return replace(c, note=f"not testable: {', '.join(missing)} not in the run")
    xa, xb = paired(values, c.a, c.b, c.metric)
    n = int(xa.size)
    if c.kind == "spread":
        if n >= MIN_PAIRS and np.array_equal(xa, xb):  # the same episodes: the same spread
            return replace(c, n=n, effect=0.0, p=1.0, p_opposite=1.0,
                           note="identical on every episode")
        forward, backward = (spread_greater_paired(xa, xb, method),
                             spread_greater_paired(xb, xa, method))
        effect = float(np.std(xa, ddof=1) - np.std(xb, ddof=1)) if n > 1 else math.nan
        return replace(c, n=n, effect=effect, p=forward.p_value,
                       p_opposite=backward.p_value, note=forward.note)
    d = xa - xb
    ci = median_interval(d) if n else NO_INTERVAL
    effect = float(np.median(d)) if n else math.nan
    identical = n >= MIN_PAIRS and bool(np.all(d == 0))  # no difference in either direction
    if c.kind == "comparable":
        res = TestResult(None, 1.0) if identical else signed_rank(d, method=method)
        scale = EQUIVALENCE_MARGIN * float(np.median(np.r_[xa, xb])) if n else math.nan
        finite = math.isfinite(ci.low) and math.isfinite(ci.high)
        equivalent = bool(finite and -scale <= ci.low and ci.high <= scale)
        beyond = bool(finite and (ci.low > scale or ci.high < -scale))
        return replace(c, n=n, effect=effect, ci_low=ci.low, ci_high=ci.high, p=res.p_value,
                       equivalent=equivalent, beyond_margin=beyond, note=res.note)
    if identical:
        return replace(c, n=n, effect=effect, ci_low=ci.low, ci_high=ci.high, p=1.0,
                       p_opposite=1.0, note="identical on every episode")
    forward, backward = signed_rank(d, c.kind, method), signed_rank(d, OPPOSITE[c.kind], method)
    return replace(c, n=n, effect=effect, ci_low=ci.low, ci_high=ci.high, p=forward.p_value,
                   p_opposite=backward.p_value, note=forward.note)


def check_claims(values: Values, method: str = "auto") -> list[Claim]:
    """Every claim of :data:`CLAIMS` with its comparisons tested (raw p-values; ``method``:
    the signed-rank test's, see :func:`~riskmpc.evaluation.analysis.statistics.signed_rank`)."""
    return [replace(cl, comparisons=tuple(check_comparison(values, c, method)
                                          for c in cl.comparisons))
            for cl in CLAIMS]


def p_values(claims: list[Claim]) -> list[float | None]:
    """The claims' raw p-values in a fixed order (for the family's Holm adjustment)."""
    return [p for cl in claims for c in cl.comparisons for p in (c.p, c.p_opposite)]


def with_holm(claims: list[Claim], adjusted: list[float | None]) -> list[Claim]:
    """``claims`` with the adjusted p-values, in the order of :func:`p_values`."""
    it = iter(adjusted)
    return [replace(cl, comparisons=tuple(replace(c, p_holm=next(it), p_opposite_holm=next(it))
                                          for c in cl.comparisons))
            for cl in claims]


def _significant(p: float | None) -> bool:
    return p is not None and p < ALPHA


def verdict(claim: Claim) -> str:
    """``"reproduced"``, ``"refuted"``, ``"not significant"`` or ``"not testable"``, by
    the rules of the module docstring, from the Holm-adjusted p-values."""
    comps = claim.comparisons
    if any(c.p is None for c in comps):
        return "not testable"
    if all(c.kind == "comparable" for c in comps):
        if all(c.equivalent for c in comps):
            return "reproduced"
        return "refuted" if any(c.beyond_margin for c in comps) else "not significant"
    if any(_significant(c.p_opposite_holm) for c in comps):
        return "refuted"
    if all(_significant(c.p_holm) for c in comps):
        return "reproduced"
    return "not significant"


def resample(values: Values, episodes: list[int], draw: np.ndarray) -> Values:
    """``values`` on the episodes ``episodes[draw]`` (a bootstrap draw of indices into
    ``episodes``), renumbered 0..n-1, for every agent and metric alike (paired)."""
    picked = [episodes[i] for i in draw]
    return {agent: {metric: {j: per[e] for j, e in enumerate(picked) if e in per}
                    for metric, per in metrics.items()}
            for agent, metrics in values.items()}


def stability(values: Values, claims: list[Claim], resamples: int = RESAMPLES,
              seed: int = STABILITY_SEED) -> list[float | None]:
    """Per claim, the share of bootstrap resamples of the paper agents' common episodes in
    which its verdict is the same as in ``claims`` (with Holm-adjusted p-values); None
    for a claim that is not testable."""
    present = [a for a in PAPER_AGENTS if a in values and values[a]["total_cost"]]
    episodes = sorted(set.intersection(*(set(values[a]["total_cost"]) for a in present))) \
        if present else []
    verdicts = [verdict(cl) for cl in claims]
    if len(episodes) < MIN_PAIRS:
        return [None] * len(claims)
    rng = np.random.default_rng(seed)
    same = np.zeros(len(claims))
    sub = {a: values[a] for a in present}
    for _ in range(resamples):
        draw = rng.integers(0, len(episodes), len(episodes))
        checked = check_claims(resample(sub, episodes, draw), method="approx")
        checked = with_holm(checked, holm(p_values(checked)))
        same += [verdict(cl) == v for cl, v in zip(checked, verdicts, strict=False)]
    return [None if v == "not testable" else float(k / resamples)
            for k, v in zip(same, verdicts, strict=False)]


def stable_verdict(claim: Claim, share: float | None) -> str:
    """The verdict with its stability: "fragile (reproduced in 71 % of resamples)" when a
    "reproduced"/"refuted" verdict holds in fewer than :data:`STABLE_SHARE` of them,
    else the verdict with its share."""
    v = verdict(claim)
    if share is None:
        return v
    if v in ("reproduced", "refuted") and share < STABLE_SHARE:
        return f"fragile ({v} in {share:.0%} of resamples)"
    return f"{v} (stable: {share:.0%} of resamples)" if v in ("reproduced", "refuted") \
        else f"{v} ({share:.0%} of resamples)"
