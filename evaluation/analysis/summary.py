"""Statistics over episodes: per (agent, metric) the mean with a 95% interval inside the
metric's range, cost ratios to the oracle and the best agent, and paired Wilcoxon signed-rank tests of
``risk-averse`` against each baseline with the median paired difference and its interval.

Every comparison between agents is paired: it uses the episodes where both agents have an
``ok`` record (:func:`common_episodes`), and says how many.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from riskmpc.evaluation.analysis.metrics import METRICS, metric_info
from riskmpc.evaluation.analysis.statistics import NO_INTERVAL, mean_interval, median_interval, signed_rank

REFERENCE_AGENT = "risk-averse"
TESTED_METRICS = ("total_cost", "tracking_error", "violations")

#: ``{agent: {metric: {episode: value}}}`` of the ok episodes (see :func:`metric_values`).
Values = dict[str, dict[str, dict[int, float]]]


@dataclass(frozen=True)
class Stat:
    """Over ``n`` episodes: mean, median, sample std (ddof = 1) and the 95% interval of
    the mean (``ci_method``: Wilson, BCa bootstrap, t or constant; see
    :func:`riskmpc.evaluation.analysis.statistics.mean_interval`), inside the metric's range."""

    n: int
    mean: float
    std: float
    ci_low: float
    ci_high: float
    median: float = math.nan
    ci_method: str = "none"


@dataclass(frozen=True)
class PairedTest:
    """Two-sided Wilcoxon signed-rank test of ``REFERENCE_AGENT`` vs ``baseline`` on one
    metric, over the ``n`` episodes both finished.

    ``median_difference`` is the median of (reference - baseline), ``ci_low/ci_high`` its
    distribution-free 95% interval; ``p_value``/``statistic`` are None when the test was
    not run (see ``note``); ``p_holm`` is the Holm-adjusted p-value over the report's
    whole family of tests (set by the report).
    """

    baseline: str
    metric: str
    n: int
    median_difference: float
    statistic: float | None
    p_value: float | None
    note: str
    ci_low: float = math.nan
    ci_high: float = math.nan
    p_holm: float | None = None


def describe(values: list[float], metric: str = "total_cost") -> Stat:
    """:class:`Stat` of the finite ``values`` (null/NaN are left out) of ``metric``."""
    x = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    n = x.size
    if n == 0:
        return Stat(0, math.nan, math.nan, math.nan, math.nan)
    info = metric_info(metric)
    ci = mean_interval(x, info.kind, info.low, info.high)
    std = float(x.std(ddof=1)) if n > 1 else math.nan
    return Stat(n, float(x.mean()), std, ci.low, ci.high, float(np.median(x)), ci.method)


def oracle_agent(records: list[dict[str, Any]], agents: list[str]) -> str | None:
    """The cost-ratio reference: the first agent (in ``agents`` order) built with the true theta."""
    oracles = {r["agent"] for r in records if r.get("oracle")}
    return next((a for a in agents if a in oracles), None)


def metric_values(records: list[dict[str, Any]], agents: list[str]) -> Values:
    """``{agent: {metric: {episode: value}}}`` of the ok episodes, oracle_ratio included
    (``total_cost / oracle total_cost`` on the same episode, when an oracle ran) and
    ``best_ratio`` (``total_cost / the lowest total_cost of the episode``)."""
    out: Values = {a: {m: {} for m in METRICS} for a in agents}
    for rec in records:
        if rec["status"] == "ok" and rec["agent"] in out:
            for metric, value in rec["metrics"].items():
                if metric in METRICS:
                    out[rec["agent"]][metric][rec["episode"]] = (
                        math.nan if value is None else float(value))
    oracle = oracle_agent(records, agents)
    best: dict[int, float] = {}
    for agent in agents:
        for e, c in out[agent]["total_cost"].items():
            best[e] = min(best.get(e, math.inf), c)
    for agent in agents:
        costs = out[agent]["total_cost"]
        reference = out[oracle]["total_cost"] if oracle else {}
        out[agent]["oracle_ratio"] = {e: c / reference[e] for e, c in costs.items()
                                if e in reference and reference[e] > 0}
        out[agent]["best_ratio"] = {e: c / best[e] for e, c in costs.items() if best[e] > 0}
    return out


def beats_oracle(values: Values, oracle: str) -> dict[str, tuple[int, int]]:
    """Per agent other than ``oracle``: ``(episodes it cost less than the oracle, episodes
    both finished)``."""
    return {agent: (sum(r < 1.0 for r in per["oracle_ratio"].values()), len(per["oracle_ratio"]))
            for agent, per in values.items() if agent != oracle and per["oracle_ratio"]}


def finished_episodes(values: Values) -> dict[str, set[int]]:
    """The episodes each agent finished ok (those with a total cost)."""
    return {agent: set(per["total_cost"]) for agent, per in values.items()}


def common_episodes(values: Values, agents: list[str] | None = None) -> set[int]:
    """Episodes that every one of ``agents`` (default: every agent with at least one ok
    episode) finished ok: the set on which their numbers are comparable."""
    done = finished_episodes(values)
    sets = [done[a] for a in (agents if agents is not None else done) if done.get(a)]
    return set.intersection(*sets) if sets else set()


def summarise(values: Values, episodes: set[int] | None = None) -> dict[str, dict[str, Stat]]:
    """``{agent: {metric: Stat}}`` from :func:`metric_values`, over ``episodes`` only
    (default: every ok episode of each agent)."""
    return {agent: {m: describe([x for e, x in v.items() if episodes is None or e in episodes],
                                m)
                    for m, v in per.items()}
            for agent, per in values.items()}


def paired(values: Values, a: str, b: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """``(x_a, x_b)`` of ``metric`` over the episodes where both are finite, in episode order."""
    xa, xb = values[a][metric], values[b][metric]
    episodes = sorted(e for e in set(xa) & set(xb)
                      if math.isfinite(xa[e]) and math.isfinite(xb[e]))
    return np.array([xa[e] for e in episodes]), np.array([xb[e] for e in episodes])


def paired_tests(values: Values, baselines: list[str]) -> tuple[list[PairedTest], str | None]:
    """Signed-rank tests of ``risk-averse`` vs each of ``baselines`` on
    :data:`TESTED_METRICS`; returns the tests and a note if they were all skipped."""
    if REFERENCE_AGENT not in values:
        return [], f"paired tests skipped: agent {REFERENCE_AGENT!r} is not in this run"
    tests = []
    for baseline in baselines:
        if baseline == REFERENCE_AGENT:
            continue
        for metric in TESTED_METRICS:
            ref, other = paired(values, REFERENCE_AGENT, baseline, metric)
            d = ref - other
            ci = median_interval(d) if d.size else NO_INTERVAL
            res = signed_rank(d)
            tests.append(PairedTest(baseline, metric, int(d.size),
                                    float(np.median(d)) if d.size else math.nan,
                                    res.statistic, res.p_value, res.note, ci.low, ci.high))
    return tests, None


def with_holm(tests: list[PairedTest], adjusted: list[float | None]) -> list[PairedTest]:
    """``tests`` with their Holm-adjusted p-values ``adjusted`` (same order)."""
    return [replace(t, p_holm=p) for t, p in zip(tests, adjusted, strict=True)]
