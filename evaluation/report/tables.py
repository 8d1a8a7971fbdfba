"""The report's tables as text: plain, Markdown and CSV (see :mod:`riskmpc.evaluation.report.report`)."""

from __future__ import annotations

import csv
import io
import json
import math
import statistics
from typing import Any

from riskmpc.evaluation.analysis.claims import Claim, stable_verdict
from riskmpc.evaluation.analysis.metrics import DERIVED, METRICS, metric_info
from riskmpc.evaluation.analysis.summary import REFERENCE_AGENT, PairedTest, Stat, Values

HEADER = ["metric", "agent", "n", "mean", "median", "std", "95% CI of the mean", "CI method"]
SYMBOL = {"less": "<", "greater": ">", "spread": "varies more than", "comparable": "~"}
TEST = {"less": "Wilcoxon, one-sided", "greater": "Wilcoxon, one-sided",
        "spread": "paired spread (signed-rank), one-sided", "comparable": "equivalence (+ Wilcoxon p)"}


def label(metric: str) -> str:
    """``label [unit]`` of a metric (or of ``"oracle_ratio"``)."""
    info = metric_info(metric)
    return f"{info.label} [{info.unit}]" if info.unit and info.unit != "fraction" else info.label


def fmt(x: float | None) -> str:
    """A number for a table: 4 significant digits, integers from 1000 on, n/a if missing."""
    if x is None or not math.isfinite(x):
        return "n/a"
    return f"{x:.0f}" if 1e3 <= abs(x) < 1e7 else f"{x:.4g}"


def fmt_p(p: float | None) -> str:
    """A p-value: 2 significant digits, n/a if the test did not run."""
    return "n/a" if p is None else f"{p:.2g}"


def interval(low: float, high: float) -> str:
    """``[low, high]``, or n/a."""
    return "n/a" if not (math.isfinite(low) and math.isfinite(high)) else \
        f"[{fmt(low)}, {fmt(high)}]"


def cell(s: Stat, metric: str) -> str:
    """``mean [95% CI]``, as ``k/n [CI]`` for a fraction."""
    if s.n == 0:
        return "n/a"
    if metric_info(metric).kind == "fraction":
        return f"{round(s.mean * s.n)}/{s.n} [{s.ci_low:.2f}, {s.ci_high:.2f}]"
    ci = interval(s.ci_low, s.ci_high)
    return fmt(s.mean) if ci == "n/a" else f"{fmt(s.mean)} {ci}"


def fmt_seconds(x: float | None) -> str:
    """A duration [s] in a human unit, 3 significant digits: ``1.52 s``, ``0.0936 ms``
    (from 0.01 ms), ``0.0148 us`` (below), ``0 ms``."""
    if x is None or not math.isfinite(x):
        return "n/a"
    if abs(x) >= 1.0:
        return f"{x:.3g} s"
    return f"{x * 1e3:.3g} ms" if abs(x) >= 1e-5 or x == 0 else f"{x * 1e6:.3g} us"


def rows(summary: dict[str, dict[str, Stat]], metrics: tuple[str, ...]) -> list[list[str]]:
    """One row per (metric, agent) under :data:`HEADER`; durations in ms or s (:func:`fmt_seconds`)."""
    out = []
    for metric in metrics:
        seconds = metric_info(metric).unit == "s"
        num, name = (fmt_seconds, metric_info(metric).label) if seconds else (fmt, label(metric))
        for agent, per in summary.items():
            s = per[metric]
            ci = "n/a" if not (math.isfinite(s.ci_low) and math.isfinite(s.ci_high)) else \
                f"[{num(s.ci_low)}, {num(s.ci_high)}]"
            out.append([name, agent, str(s.n), num(s.mean), num(s.median), num(s.std), ci,
                        s.ci_method])
    return out


def plain(header: list[str], body: list[list[str]]) -> str:
    """Aligned plain text (what ``riskmpc evaluate`` prints)."""
    table = [header] + body
    widths = [max(len(r[i]) for r in table) for i in range(len(header))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=False)).rstrip() for r in table)


def markdown(header: list[str], body: list[list[str]]) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    return "\n".join(lines)


def compact(summary: dict[str, dict[str, Stat]], metrics: tuple[str, ...]) -> str:
    """Agents as rows, ``mean [95% CI]`` per metric."""
    body = [[f"`{agent}`"] + [cell(per[m], m) for m in metrics] for agent, per in summary.items()]
    return markdown(["agent"] + [label(m) for m in metrics], body)


def tests_markdown(tests: list[PairedTest], note: str | None) -> str:
    """The paired tests of the reference agent against each baseline."""
    if note:
        return note + "."
    header = ["baseline", "metric", "n pairs", f"median({REFERENCE_AGENT} - baseline) [95% CI]",
              "W", "p (two-sided)", "p (Holm)", "note"]
    body = [[t.baseline, label(t.metric), str(t.n),
             f"{fmt(t.median_difference)} {interval(t.ci_low, t.ci_high)}", fmt(t.statistic),
             fmt_p(t.p_value), fmt_p(t.p_holm), t.note] for t in tests]
    return markdown(header, body) if body else "no baselines to test against."


def claims_markdown(claims: list[Claim], shares: list[float | None] | None = None) -> str:
    """One row per comparison; the claim and its verdict (with its stability over
    bootstrap resamples, ``shares``, when given) on its first row."""
    shares = shares or [None] * len(claims)
    header = ["claim", "verdict", "comparison", "test", "n", "effect [95% CI]",
              "p claimed (Holm)", "p opposite (Holm)"]
    body = []
    for cl, share in zip(claims, shares, strict=False):
        for i, c in enumerate(cl.comparisons):
            effect = (f"std diff {fmt(c.effect)}" if c.kind == "spread" else
                      f"{fmt(c.effect)} {interval(c.ci_low, c.ci_high)}")
            if c.kind == "comparable":
                effect += (" (equivalent)" if c.equivalent else " (differs by more than the "
                           "margin)" if c.beyond_margin else " (not shown equivalent)")
            body.append([f"{cl.key}. {cl.text}" if i == 0 else "",
                         f"**{stable_verdict(cl, share)}**" if i == 0 else "",
                         f"`{c.a}` {SYMBOL[c.kind]} `{c.b}`, {label(c.metric)}", TEST[c.kind],
                         str(c.n), effect if c.n else c.note,
                         fmt_p(c.p_holm), fmt_p(c.p_opposite_holm)])
    return markdown(header, body)


def summary_csv(summary: dict[str, dict[str, Stat]]) -> str:
    """Every (agent, metric) statistic, full precision."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["agent", "metric", "n", "mean", "median", "std", "ci95_low", "ci95_high",
                     "ci_method"])
    for agent, per in summary.items():
        for metric, s in per.items():
            writer.writerow([agent, metric, s.n] + [("" if not math.isfinite(v) else repr(v))
                                                    for v in (s.mean, s.median, s.std,
                                                              s.ci_low, s.ci_high)]
                            + [s.ci_method])
    return buf.getvalue()


def episodes_csv(records: list[dict[str, Any]], values: Values) -> str:
    """One row per record: status, true theta, every metric and the cost ratios."""
    names = list(METRICS) + list(DERIVED)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["agent", "episode", "status", "true_mass", "true_length"] + names)
    for rec in records:
        per = values.get(rec["agent"], {})
        row = [per.get(m, {}).get(rec["episode"], math.nan) for m in names]
        writer.writerow([rec["agent"], rec["episode"], rec["status"], *rec["theta_true"]]
                        + [("" if not math.isfinite(v) else repr(v)) for v in row])
    return buf.getvalue()


def provenance_markdown(sessions: list[dict[str, Any]]) -> str:
    """Sessions (times, commit, versions, CPU) and the last session's resolved configs."""
    if not sessions:
        return "No provenance recorded (a run made before riskmpc recorded provenance.json)."
    header = ["session", "start (UTC)", "end (UTC)", "wall time [s]", "git commit", "CPU"]
    body = []
    for i, s in enumerate(sessions, start=1):
        git = s.get("git")
        commit = "n/a" if not git else git["commit"][:12] + (" (modified)" if git["dirty"] else "")
        body.append([str(i), s["start"], s["end"] or "not closed (stopped)",
                     fmt(s["wall_time_s"]), commit,
                     f"{s['cpu']['model']} ({s['cpu']['cores']} cores)"])
    last = sessions[-1]
    versions = ", ".join(f"{k} {v}" for k, v in last["versions"].items() if v)
    parts = [markdown(header, body), "", f"Versions: {versions}. Platform: {last['platform']}.",
             "", "Resolved agent configs (every key, defaults included):", ""]
    for agent, config in last["agent_configs"].items():
        parts.append(f"- `{agent}`: `{json.dumps(config, sort_keys=True)}`")
    if any(s["agent_configs"] != last["agent_configs"] or s["versions"] != last["versions"]
           for s in sessions):
        parts += ["", "The sessions differ in agent configs or versions: see provenance.json."]
    return "\n".join(parts)


def identifiability(values: Values, common: set[int]) -> list[str]:
    """The report's identifiability section: per agent, over the ``common`` episodes, the
    median Cramer-Rao bound along the least-informed direction of its own data (metric
    ``crlb_least``), the median ratio of its final estimation error to that bound, in how
    many episodes that direction is mostly the mass, and in how many its data carried no
    information at all (a blind region). Empty for a run without the metric."""
    rows = []
    for agent, metrics in values.items():
        crlb = [metrics["crlb_least"].get(e, math.nan) for e in sorted(common)
                if e in metrics["crlb_least"]]
        if not crlb:
            continue
        finite = [c for c in crlb if math.isfinite(c)]
        errors = [metrics["estimation_error"].get(e, math.nan) / metrics["crlb_least"][e]
                  for e in sorted(common) if math.isfinite(metrics["crlb_least"].get(e, math.nan))]
        errors = [r for r in errors if math.isfinite(r)]
        mass = sum(metrics["least_informed_mass"].get(e, 0.0) > math.sqrt(0.5) for e in common)
        rows.append(f"| `{agent}` | {fmt(_median(finite))} | {fmt(_median(errors))} | "
                    f"{mass}/{len(crlb)} | {len(crlb) - len(finite)}/{len(crlb)} |")
    if not rows:
        return []
    return ["## Identifiability", "",
            "Fisher information of theta in each episode's own data, at theta* (metric "
            "`crlb_least` in [episodes.csv](episodes.csv)): the Cramer-Rao bound on the std "
            "of any unbiased estimate along the direction the data pin down worst. A final "
            "error ||theta_hat - theta*|| of the order of the CRLB is about as good as the "
            "data allow; no information means the data cannot identify theta (a blind "
            "region, such as a pole hanging at rest).", "",
            "| agent | CRLB, least-informed direction (median) | final error / CRLB (median) "
            "| least-informed is mostly m | no information |",
            "|---|---|---|---|---|", *rows, ""]


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else math.nan
