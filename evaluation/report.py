"""The report of a results folder: ``summary.md``, ``summary.csv``, ``episodes.csv``,
figures, ``report.md``.

:func:`write_report` rebuilds everything from the saved results (``riskmpc report DIR``),
so it works on a finished, an interrupted or a resumed run alike.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

from riskmpc.evaluation import metrics as metrics_module
from riskmpc.evaluation.metrics import METRICS, REGRET
from riskmpc.evaluation.presets import EnvSpec
from riskmpc.evaluation.store import ResultsStore, write_atomic
from riskmpc.evaluation.summary import (REFERENCE_AGENT, PairedTest, Stat, metric_values,
                                        oracle_agent, paired_tests, summarise)

#: Shown in the printed table and report.md; summary.csv/md hold every metric.
MAIN_METRICS = ("total_cost", "tracking_error", "estimation_error", "violations", "success",
                "regret", "act_time_median")
FIGURES = {"metrics.png": "The paper's four metrics: mean per agent, error bars one standard "
                          "deviation.",
           "angle.png": "Pole angle q(t): median and 10-90% band over episodes; dashed: "
                        "upright (pi), dotted: the constraint -pi.",
           "estimates.png": "Parameter estimates with their credible box over one episode, "
                            "against the truth.",
           "estimation_error.png": "Estimation error over time: median and 10-90% band.",
           "radius.png": "Ambiguity radius eps_k over time: median and 10-90% band."}


def _label(metric: str) -> str:
    info = REGRET if metric == "regret" else METRICS[metric]
    return f"{info.label} [{info.unit}]" if info.unit else info.label


def _fmt(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "n/a"
    return f"{x:.0f}" if 1e3 <= abs(x) < 1e7 else f"{x:.4g}"


def _rows(summary: dict[str, dict[str, Stat]], metrics: tuple[str, ...]) -> list[list[str]]:
    rows = []
    for metric in metrics:
        for agent, per in summary.items():
            s = per[metric]
            rows.append([_label(metric), agent, str(s.n), _fmt(s.mean), _fmt(s.std),
                         f"[{_fmt(s.ci_low)}, {_fmt(s.ci_high)}]"])
    return rows


HEADER = ["metric", "agent", "n", "mean", "std", "95% CI of the mean"]


def format_table(summary: dict[str, dict[str, Stat]], metrics: tuple[str, ...] = MAIN_METRICS
                 ) -> str:
    """The summary as aligned plain text (what ``riskmpc evaluate`` prints)."""
    rows = [HEADER] + _rows(summary, metrics)
    widths = [max(len(r[i]) for r in rows) for i in range(len(HEADER))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def _markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _compact_markdown(summary: dict[str, dict[str, Stat]], metrics: tuple[str, ...]) -> str:
    """Agents as rows, ``mean ± std`` per metric: the paper's figure as a table."""
    def cell(s: Stat) -> str:
        return f"{_fmt(s.mean)} ± {_fmt(s.std)}" if math.isfinite(s.std) else _fmt(s.mean)

    rows = [[f"`{agent}`"] + [cell(per[m]) for m in metrics] for agent, per in summary.items()]
    return _markdown(["agent"] + [_label(m) for m in metrics], rows)


def _tests_markdown(tests: list[PairedTest], note: str | None) -> str:
    if note:
        return note + "."
    header = ["baseline", "metric", "n pairs", f"median({REFERENCE_AGENT} - baseline)",
              "W", "p (two-sided)", "note"]
    rows = [[t.baseline, _label(t.metric), str(t.n), _fmt(t.median_difference),
             _fmt(t.statistic), _fmt(t.p_value), t.note] for t in tests]
    return _markdown(header, rows) if rows else "no baselines to test against."


def _csv(summary: dict[str, dict[str, Stat]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["agent", "metric", "n", "mean", "std", "ci95_low", "ci95_high"])
    for agent, per in summary.items():
        for metric, s in per.items():
            writer.writerow([agent, metric, s.n] + [("" if not math.isfinite(v) else repr(v))
                                                    for v in (s.mean, s.std, s.ci_low,
                                                              s.ci_high)])
    return buf.getvalue()


def _episodes_csv(records: list[dict[str, Any]], values: dict[str, dict[str, dict[int, float]]]
                  ) -> str:
    """One row per record: status, true theta, every metric and the regret."""
    names = list(METRICS) + ["regret"]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["agent", "episode", "status", "true_mass", "true_length"] + names)
    for rec in records:
        per = values.get(rec["agent"], {})
        row = [per.get(m, {}).get(rec["episode"], math.nan) for m in names]
        writer.writerow([rec["agent"], rec["episode"], rec["status"], *rec["theta_true"]]
                        + [("" if not math.isfinite(v) else repr(v)) for v in row])
    return buf.getvalue()


def write_report(out: Path, *, figures: bool = True) -> str:
    """Write the summary, the tests, the figures and ``report.md`` into ``out``.

    Returns the printed table. Figures need the ``report`` extra; without it they are
    skipped with a note in ``report.md``.
    """
    store = ResultsStore.open(out)
    config = store.config
    agents = list(config["agents"])
    records = store.records()
    values = metric_values(records, agents)
    summary = summarise(values)
    oracle = oracle_agent(records, agents)
    tests, note = paired_tests(values, [a for a in agents if a != oracle])
    all_metrics = tuple(METRICS) + ("regret",)
    failures = _failures(records)
    tests_md = _tests_markdown(tests, note)
    write_atomic(Path(out) / "summary.csv", _csv(summary))
    write_atomic(Path(out) / "episodes.csv", _episodes_csv(records, values))
    write_atomic(Path(out) / "summary.md", "# Summary\n\n" + _markdown(
        HEADER, _rows(summary, all_metrics)) + "\n\n## Paired Wilcoxon signed-rank tests\n\n"
        + tests_md + "\n")
    figure_note = _write_figures(store, summary, records, agents, config) if figures else \
        "figures not requested"
    write_atomic(Path(out) / "report.md", _report_md(config, summary, tests_md, failures,
                                                     figure_note, store.notes, oracle))
    return format_table(summary)


def _failures(records: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for rec in records:
        if rec["status"] != "ok":
            out.setdefault(rec["agent"], []).append(rec)
    return out


def _write_figures(store: ResultsStore, summary: dict[str, dict[str, Stat]],
                   records: list[dict[str, Any]], agents: list[str], config: dict[str, Any]
                   ) -> str | None:
    try:
        from riskmpc.evaluation import plots
        import matplotlib  # noqa: F401
    except ImportError:
        return "figures skipped: install the 'report' extra (pip install 'riskmpc[report]')"
    trajs: dict[str, list[Any]] = {a: [] for a in agents}
    episodes: dict[str, dict[int, Any]] = {a: {} for a in agents}
    for rec in records:
        if rec["status"] == "ok" and rec["agent"] in trajs:
            traj = store.trajectory(rec)
            trajs[rec["agent"]].append(traj)
            episodes[rec["agent"]][rec["episode"]] = traj
    trajs = {a: t for a, t in trajs.items() if t}
    if not trajs:
        return "figures skipped: no episode finished"
    dt = EnvSpec(**config["env"]).model().dt
    root = store.root
    plots.plot_metrics({a: summary[a] for a in trajs}, root / "metrics.png", config["episodes"])
    plots.plot_angle(trajs, root / "angle.png", dt)
    common = set.intersection(*(set(e) for a, e in episodes.items() if e))
    first = min(common) if common else min(min(e) for e in episodes.values() if e)
    plots.plot_estimates({a: e[first] for a, e in episodes.items() if first in e},
                         root / "estimates.png", dt, first)
    plots.plot_over_time(trajs, root / "estimation_error.png", dt, "estimation_error")
    plots.plot_over_time(trajs, root / "radius.png", dt, "radius")
    return None


def _report_md(config: dict[str, Any], summary: dict[str, dict[str, Stat]], tests_md: str,
               failures: dict[str, list[dict[str, Any]]], figure_note: str | None,
               notes: list[str], oracle: str | None) -> str:
    env = config["env"]
    theta = "drawn from the prior per episode" if env["params"] is None else \
        f"m = {env['params'][0]} kg, l = {env['params'][1]} m"
    parts = [f"# riskmpc evaluation: {config['name']}", "",
             f"{config['episodes']} episodes per agent of {config['max_steps']} steps, root seed "
             f"{config['seed']}, true theta {theta}, sigma_w = {env['noise_std']}, "
             f"x0 = {env['initial_state']}. Agents: {', '.join(config['agents'])}. "
             "Every agent meets the same true theta and noise in episode i (common random "
             "numbers).", "",
             "Regret reference: " + (f"`{oracle}`." if oracle else "none (no oracle in the run: "
                                     "regret is n/a)."), "",
             "## Summary", "", "Mean ± one standard deviation over the finished episodes:", "",
             _compact_markdown(summary, MAIN_METRICS), "",
             "With the 95% t-interval of the mean:", "",
             _markdown(HEADER, _rows(summary, MAIN_METRICS)), "",
             "All metrics: [summary.md](summary.md), [summary.csv](summary.csv); per episode: "
             "[episodes.csv](episodes.csv).", "",
             f"## Paired tests: `{REFERENCE_AGENT}` against each baseline", "", tests_md, ""]
    if failures or notes:
        parts += ["## Problems", ""]
        parts += [f"- {n}" for n in notes]
        for agent, recs in failures.items():
            parts.append(f"- `{agent}`: {len(recs)} episode(s) failed; first error: "
                         f"{recs[0]['error']}")
        parts.append("")
    parts += ["## Figures", ""]
    if figure_note:
        parts += [figure_note, ""]
    else:
        for name, caption in FIGURES.items():
            parts += [f"![{caption}]({name})", "", caption, ""]
    parts += ["## Metric definitions", "", metrics_module.__doc__.strip(), ""]
    return "\n".join(parts)
