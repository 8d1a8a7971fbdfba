"""Statistics over episodes: mean, std and a 95% interval per (agent, metric), regret
against the oracle, and paired Wilcoxon signed-rank tests of ``risk-averse`` against each
baseline."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import stdtrit

from riskmpc.evaluation.metrics import METRICS

REFERENCE_AGENT = "risk-averse"
TESTED_METRICS = ("total_cost", "tracking_error", "violations")
MIN_PAIRS = 6  # below this a two-sided signed-rank test cannot reach p < 0.05


@dataclass(frozen=True)
class Stat:
    """Mean, sample std (ddof = 1) and the 95% t-interval of the mean over ``n`` episodes."""

    n: int
    mean: float
    std: float
    ci_low: float
    ci_high: float


@dataclass(frozen=True)
class PairedTest:
    """Wilcoxon signed-rank test of ``REFERENCE_AGENT`` vs ``baseline`` on one metric.

    ``median_difference`` is the median of (reference - baseline) over paired episodes;
    ``p_value``/``statistic`` are None when the test was skipped (see ``note``).
    """

    baseline: str
    metric: str
    n: int
    median_difference: float
    statistic: float | None
    p_value: float | None
    note: str


def describe(values: list[float]) -> Stat:
    """:class:`Stat` of the finite ``values`` (null/NaN are left out)."""
    x = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    n = x.size
    if n == 0:
        return Stat(0, math.nan, math.nan, math.nan, math.nan)
    mean = float(x.mean())
    if n == 1:
        return Stat(1, mean, math.nan, math.nan, math.nan)
    std = float(x.std(ddof=1))
    half = float(stdtrit(n - 1, 0.975)) * std / math.sqrt(n)  # Student-t quantile
    return Stat(n, mean, std, mean - half, mean + half)


def oracle_agent(records: list[dict[str, Any]], agents: list[str]) -> str | None:
    """The regret reference: the first agent (in ``agents`` order) built with the true theta."""
    oracles = {r["agent"] for r in records if r.get("oracle")}
    return next((a for a in agents if a in oracles), None)


def metric_values(records: list[dict[str, Any]], agents: list[str]
                  ) -> dict[str, dict[str, dict[int, float]]]:
    """``{agent: {metric: {episode: value}}}`` of the ok episodes, regret included
    (``total_cost / oracle total_cost`` on the same episode, when an oracle ran)."""
    out: dict[str, dict[str, dict[int, float]]] = {a: {m: {} for m in METRICS} for a in agents}
    for rec in records:
        if rec["status"] == "ok" and rec["agent"] in out:
            for metric, value in rec["metrics"].items():
                if metric in METRICS:
                    out[rec["agent"]][metric][rec["episode"]] = (
                        math.nan if value is None else float(value))
    oracle = oracle_agent(records, agents)
    for agent in agents:
        costs = out[agent]["total_cost"]
        reference = out[oracle]["total_cost"] if oracle else {}
        out[agent]["regret"] = {e: c / reference[e] for e, c in costs.items()
                                if e in reference and reference[e] > 0}
    return out


def summarise(values: dict[str, dict[str, dict[int, float]]]) -> dict[str, dict[str, Stat]]:
    """``{agent: {metric: Stat}}`` from :func:`metric_values`."""
    return {agent: {m: describe(list(v.values())) for m, v in per.items()}
            for agent, per in values.items()}


def paired_tests(values: dict[str, dict[str, dict[int, float]]], baselines: list[str]
                 ) -> tuple[list[PairedTest], str | None]:
    """Signed-rank tests of ``risk-averse`` vs each of ``baselines`` on
    :data:`TESTED_METRICS`; returns the tests and a note if they were all skipped."""
    if REFERENCE_AGENT not in values:
        return [], f"paired tests skipped: agent {REFERENCE_AGENT!r} is not in this run"
    tests = []
    for baseline in baselines:
        if baseline == REFERENCE_AGENT:
            continue
        for metric in TESTED_METRICS:
            ref, other = values[REFERENCE_AGENT][metric], values[baseline][metric]
            episodes = sorted(e for e in set(ref) & set(other)
                              if math.isfinite(ref[e]) and math.isfinite(other[e]))
            d = np.array([ref[e] - other[e] for e in episodes])
            tests.append(_signed_rank(baseline, metric, d))
    return tests, None


def _signed_rank(baseline: str, metric: str, d: np.ndarray) -> PairedTest:
    median = float(np.median(d)) if d.size else math.nan
    if d.size < MIN_PAIRS:
        return PairedTest(baseline, metric, int(d.size), median, None, None,
                          f"skipped: {d.size} paired episodes, need >= {MIN_PAIRS}")
    if np.all(d == 0):
        return PairedTest(baseline, metric, int(d.size), median, None, None,
                          "skipped: identical on every episode")
    from scipy import stats  # slow to import (~1 s): only when a test runs

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ties and zeros: scipy falls back to the normal approx.
        res = stats.wilcoxon(d)
    return PairedTest(baseline, metric, int(d.size), median, float(res.statistic),
                      float(res.pvalue), "")
