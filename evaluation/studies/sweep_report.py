"""The report of a sweep folder (:mod:`riskmpc.evaluation.studies.sweep`): ``sweep.csv``,
``sweep.md`` and the maps in ``heatmaps/``, rebuilt from the cells' saved results
(``riskmpc report DIR``), of a finished or an interrupted sweep alike.

``sweep.csv`` is tidy: one row per (cell, agent, metric) with the swept values, whether
the cell's theta* is in the prior, ``n`` (the episodes every agent of the cell finished),
the mean and its 95% interval (:func:`riskmpc.evaluation.analysis.statistics.mean_interval`), and
per (cell, learner, metric) a ``difference`` row: the mean paired difference learner -
reference on those episodes with its interval, the paired Wilcoxon signed-rank p-value
(``scipy.stats.wilcoxon`` through :func:`~riskmpc.evaluation.analysis.statistics.signed_rank`)
and its Holm adjustment over the cells of that (learner, metric) map.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from riskmpc.evaluation.analysis.metrics import metric_info
from riskmpc.evaluation.analysis.statistics import ALPHA, holm, mean_interval, signed_rank
from riskmpc.evaluation.analysis.summary import common_episodes, describe, metric_values, oracle_agent, paired
from riskmpc.evaluation.report.report import CallRunner, one_by_one
from riskmpc.evaluation.report.style import FLOOR_AGENTS, ordered
from riskmpc.evaluation.results.store import ResultsStore, StoreError, write_atomic
from riskmpc.evaluation.studies.rows import COLUMNS, CSV_METRICS, DIFFERENCE_METRICS, Row
from riskmpc.evaluation.studies.sweep import CELLS, INDEX


def read_index(out: Path) -> dict[str, Any]:
    """``sweep.json`` of the sweep folder ``out``."""
    path = Path(out) / INDEX
    if not path.is_file():
        raise StoreError(f"{out} is not a sweep folder (no {INDEX})")
    return json.loads(path.read_text(encoding="utf-8"))


def is_sweep(out: Path) -> bool:
    """Whether ``out`` is a sweep folder (rather than a single run's)."""
    return (Path(out) / INDEX).is_file()


def sweep_rows(out: Path, run_calls: CallRunner = one_by_one
               ) -> tuple[dict[str, Any], list[str], list[Row]]:
    """``(index, agents, rows)`` of the sweep in ``out``; cells not started yet are left
    out. ``run_calls`` computes the cells' rows (e.g. in other processes: the same rows
    whichever it is)."""
    index = read_index(out)
    started = [(_cell_rows, Path(out), cell, index["reference"]) for cell in index["cells"]
               if (Path(out) / CELLS / cell["name"] / "config.json").is_file()]
    if not started:
        raise StoreError(f"no cell of the sweep in {out} has results (no {out}/{CELLS}/<cell>/"
                         "config.json): nothing to rebuild; run or resume the sweep")
    cells = run_calls(started)
    rows = [row for _, cell_rows in cells for row in cell_rows]
    return index, cells[-1][0], _with_holm(rows)


def _cell_rows(out: Path, cell: dict[str, Any], reference: str) -> tuple[list[str], list[Row]]:
    """The agents of one started ``cell`` (an entry of the index's cells) and its rows
    (without Holm's adjustment, which spans the cells)."""
    store = ResultsStore.open(Path(out) / CELLS / cell["name"])
    agents = ordered(list(store.config["agents"]))
    records = store.records()
    values = metric_values(records, agents)
    common = common_episodes(values)
    base = dict(cell=cell["name"], values=cell["values"], in_prior=cell["in_prior"])
    rows: list[Row] = []
    for agent in agents:
        for metric in CSV_METRICS:
            s = describe([v for e, v in values[agent][metric].items() if e in common], metric)
            rows.append(Row(**base, kind="mean", agent=agent, metric=metric, n=s.n,
                            mean=s.mean, ci_low=s.ci_low, ci_high=s.ci_high))
    for agent in learners(agents, reference, oracle_agent(records, agents)):
        for metric in DIFFERENCE_METRICS:
            rows.append(_difference(base, values, agent, reference, metric, common))
    return agents, rows


def learners(agents: list[str], reference: str, oracle: str | None) -> list[str]:
    """The agents mapped against the reference: all but the reference, the oracle and the
    floor (``random``)."""
    return [a for a in agents if a not in (reference, oracle) and a not in FLOOR_AGENTS]


def _difference(base: dict[str, Any], values: Any, agent: str, reference: str, metric: str,
                common: set[int]) -> Row:
    sub = {a: {metric: {e: v for e, v in values[a][metric].items() if e in common}}
           for a in (agent, reference)}
    x, y = paired(sub, agent, reference, metric)
    d = x - y
    ci = mean_interval(d, metric_info(metric).kind, -math.inf, math.inf)
    return Row(**base, kind="difference", agent=agent, metric=metric, n=int(d.size),
               mean=float(d.mean()) if d.size else math.nan, ci_low=ci.low, ci_high=ci.high,
               p=signed_rank(d).p_value, nonzero=int(np.count_nonzero(d)))


def _with_holm(rows: list[Row]) -> list[Row]:
    """Difference rows with Holm's adjustment over the cells of each (agent, metric)."""
    out = list(rows)
    families: dict[tuple[str, str], list[int]] = {}
    for i, row in enumerate(rows):
        if row.kind == "difference":
            families.setdefault((row.agent, row.metric), []).append(i)
    for members in families.values():
        for i, p in zip(members, holm([rows[i].p for i in members]), strict=True):
            out[i] = replace(rows[i], p_holm=p)
    return out


def rows_csv(index: dict[str, Any], rows: list[Row]) -> str:
    """``sweep.csv``: the swept keys, ``in_prior``, then :data:`COLUMNS`."""
    keys = [a["key"] for a in index["axes"]]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["cell", *keys, "in_prior", *COLUMNS])
    for r in rows:
        writer.writerow([r.cell, *(r.values[k] for k in keys), r.in_prior, r.kind, r.agent,
                         r.metric, r.n, _num(r.mean), _num(r.ci_low), _num(r.ci_high),
                         _num(r.p), _num(r.p_holm),
                         "" if r.significant is None else r.significant,
                         "" if r.nonzero is None else r.nonzero,
                         "" if r.underpowered is None else r.underpowered])
    return buf.getvalue()


def _num(value: float | None) -> str:
    return "" if value is None or not math.isfinite(value) else repr(float(value))


def write_sweep_report(out: Path, *, figures: bool = True,
                       run_calls: CallRunner = one_by_one) -> str:
    """Write ``sweep.csv``, ``sweep.md`` and (with ``figures``) ``heatmaps/`` into ``out``,
    the cells' rows and the maps computed by ``run_calls`` (as in
    :func:`~riskmpc.evaluation.report.report.write_report`: the same files whichever it
    is); returns a short text summary. Figures need the ``report`` extra."""
    out = Path(out)
    index, agents, rows = sweep_rows(out, run_calls)
    write_atomic(out / "sweep.csv", rows_csv(index, rows))
    lines = _summary_lines(index, agents, rows)
    written: list[str] = []
    if figures:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            lines.append("figures skipped: install the 'report' extra "
                         "(pip install 'riskmpc[report]')")
        else:
            from riskmpc.evaluation.studies import sweep_plots

            written = sweep_plots.draw(out / "heatmaps", index, agents, rows, run_calls)
    text = "\n".join(lines)
    figures_md = "".join(f"\n![{name}](heatmaps/{name})\n" for name in written)
    write_atomic(out / "sweep.md", f"# Sweep of {index['preset']}\n\n{text}\n\n"
                 "Every number per cell and agent: [sweep.csv](sweep.csv); each cell's "
                 f"episodes: `riskmpc report {CELLS}/<cell>` (when the cells are there)."
                 f"\n{figures_md}")
    return text


def _summary_lines(index: dict[str, Any], agents: list[str], rows: list[Row]) -> list[str]:
    done = {r.cell for r in rows}
    axes = ", ".join(f"{a['key']} in {a['values']}" for a in index["axes"])
    outside = sum(not c["in_prior"] for c in index["cells"])
    lines = [f"{len(done)} of {len(index['cells'])} cells with results ({outside} out of the "
             f"prior); swept: {axes}; agents: {', '.join(agents)}; reference: "
             f"{index['reference']}.", ""]
    for r in rows:
        if r.kind != "difference":
            continue
        both = [x for x in rows if x.kind == "difference" and x.agent == r.agent
                and x.metric == r.metric]
        if r is both[0]:
            wins = sum(bool(x.significant) and x.mean < 0 for x in both)
            losses = sum(bool(x.significant) and x.mean > 0 for x in both)
            means = np.array([x.mean for x in both if math.isfinite(x.mean)])
            span = (f"mean paired difference from {means.min():.4g} to {means.max():.4g}"
                    if means.size else "no paired episodes")
            lines.append(f"{r.agent} - {index['reference']}, {r.metric}: {span}; significantly "
                         f"lower in {wins}, higher in {losses} of {len(both)} cells (Holm, "
                         f"paired Wilcoxon, p < {ALPHA}).")
    return lines
