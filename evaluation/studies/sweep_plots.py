"""The sweep's figures (PNG, matplotlib from the ``report`` extra), from the rows of
:mod:`riskmpc.evaluation.studies.sweep_report`.

Two swept keys: per agent one figure of heatmaps (success, safe, total cost, cost / oracle) over
the two axes, and per learner and metric of the sweep's ``DIFFERENCE_METRICS`` a map of the
mean paired difference learner - reference (see :func:`_difference_map`), where a framed
cell with a star is significant (Holm-adjusted paired Wilcoxon, p < 0.05) and too few
differing pairs are marked "underpowered". One swept key: the same as lines with their 95% intervals. Cells
whose theta* lies outside the prior box are hatched (maps) or drawn as open markers
(lines). The axes are the swept values in order, one cell each (the grid need not be
even).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from riskmpc.evaluation.analysis.metrics import metric_info
from riskmpc.evaluation.analysis.statistics import MIN_PAIRS
from riskmpc.evaluation.report.plots import figure, save
from riskmpc.evaluation.report.report import CallRunner, one_by_one
from riskmpc.evaluation.report.style import color
from riskmpc.evaluation.studies.rows import DIFFERENCE_METRICS, MAP_METRICS, Row

#: Axis labels of well-known keys (with units); other keys are shown as they are.
KEY_LABELS = {"env.params.m": "true pole mass m* [kg]", "env.params.l": "true pole length l* [m]",
              "env.noise_std": "process noise sigma_w", "max_steps": "steps per episode",
              "env.track_limit": "track limit [m]", "env.force_limit": "force limit [N]"}
OUT_OF_PRIOR = "hatched: theta* outside the prior box"


def key_label(key: str) -> str:
    """The axis label of swept key ``key``."""
    if key in KEY_LABELS:
        return KEY_LABELS[key]
    parts = key.split(".")
    if parts[0] == "agent" and len(parts) >= 3:
        return f"{'.'.join(parts[1:-1])}: {parts[-1]}"
    return key


def metric_label(metric: str) -> str:
    info = metric_info(metric)
    return f"{info.label} [{info.unit}]" if info.unit and info.unit != "fraction" else info.label


def draw(folder: Path, index: dict[str, Any], agents: list[str], rows: list[Row],
         run_calls: CallRunner = one_by_one) -> list[str]:
    """Write the sweep's figures into ``folder``, drawn by ``run_calls`` (e.g. in other
    processes: the same files whichever it is); returns their file names."""
    folder.mkdir(parents=True, exist_ok=True)
    jobs = _jobs(folder, index, agents, rows)
    drawn = run_calls([job for _, job in jobs])
    # a function that had nothing to draw returns False
    return [name for (name, _), kept in zip(jobs, drawn, strict=True) if kept is not False]


#: A figure to draw: its function, then the function's arguments (the first: the path).
_Job = tuple[Any, ...]


def _jobs(folder: Path, index: dict[str, Any], agents: list[str], rows: list[Row]
          ) -> list[tuple[str, _Job]]:
    """``(file name, job)`` of each figure, each job with the rows it draws only (they
    travel to another process)."""
    axes = index["axes"]
    reference = index["reference"]
    learners = sorted({r.agent for r in rows if r.kind == "difference"}, key=agents.index)
    jobs: list[tuple[str, _Job]] = []
    if len(axes) == 2:
        for agent in agents:
            name = f"{_safe(agent)}.png"
            mine = [r for r in rows if r.kind == "mean" and r.agent == agent]
            jobs.append((name, (_agent_maps, folder / name, axes, agent, mine)))
        for agent in learners:
            for metric in DIFFERENCE_METRICS:
                name = f"{_safe(agent)}-minus-{_safe(reference)}_{metric}.png"
                mine = [r for r in rows if r.metric == metric and (
                    (r.kind == "difference" and r.agent == agent)
                    or (r.kind == "mean" and r.agent == reference))]
                jobs.append((name, (_difference_map, folder / name, axes, agent, reference,
                                    metric, mine)))
    else:
        jobs.append(("agents.png", (_lines, folder / "agents.png", axes[0], agents, rows)))
        if learners:
            name = f"minus-{_safe(reference)}.png"
            jobs.append((name, (_difference_lines, folder / name, axes[0], learners, reference,
                                rows)))
    return jobs


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in name)


def _grid(axes: list[dict[str, Any]], rows: list[Row], kind: str, agent: str, metric: str
          ) -> tuple[np.ndarray, np.ndarray, dict[tuple[int, int], Row]]:
    """Values ``(n_y, n_x)`` (NaN: no cell), out-of-prior mask and the rows by (iy, ix)."""
    (kx, vx), (ky, vy) = ((a["key"], a["values"]) for a in axes)
    values = np.full((len(vy), len(vx)), math.nan)
    outside = np.zeros_like(values, dtype=bool)
    found = {}
    for r in rows:
        if r.kind == kind and r.agent == agent and r.metric == metric:
            ix, iy = vx.index(r.values[kx]), vy.index(r.values[ky])
            values[iy, ix], outside[iy, ix] = r.mean, not r.in_prior
            found[(iy, ix)] = r
    return values, outside, found


def _heatmap(fig: Any, ax: Any, axes: list[dict[str, Any]], values: np.ndarray,
             outside: np.ndarray, cmap: str, norm: Any, label: str, texts: np.ndarray) -> Any:
    """Draw the map on ``ax``; returns its colour bar."""
    mesh = ax.pcolormesh(values, cmap=cmap, norm=norm, edgecolors="white", linewidth=0.5)
    bar = fig.colorbar(mesh, ax=ax, label=label, shrink=0.9)
    for iy, ix in zip(*np.nonzero(outside), strict=True):
        ax.add_patch(_patch(ix, iy, fill=False, hatch="//", edgecolor="0.45", linewidth=0))
    for (iy, ix), text in np.ndenumerate(texts):
        if text:
            ax.text(ix + 0.5, iy + 0.5, text, ha="center", va="center", fontsize=7,
                    color="black", bbox={"boxstyle": "round,pad=0.1", "fc": "white",
                                         "alpha": 0.6, "lw": 0})
    (kx, vx), (ky, vy) = ((a["key"], a["values"]) for a in axes)
    ax.set_xticks(np.arange(len(vx)) + 0.5, [f"{v:g}" if isinstance(v, float) else str(v)
                                            for v in vx])
    ax.set_yticks(np.arange(len(vy)) + 0.5, [f"{v:g}" if isinstance(v, float) else str(v)
                                            for v in vy])
    ax.set_xlabel(key_label(kx))
    ax.set_ylabel(key_label(ky))
    ax.set_aspect("equal")
    return bar


def _patch(ix: int, iy: int, **kwargs: Any) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle((ix, iy), 1, 1, **kwargs)


def _fmt(value: float, metric: str) -> str:
    if not math.isfinite(value):
        return ""
    if metric_info(metric).kind == "fraction":
        return f"{value:.2f}"
    return f"{value:.3g}" if abs(value) < 100 else f"{value:.0f}"


def _agent_maps(path: Path, axes: list[dict[str, Any]], agent: str, rows: list[Row]) -> bool:
    """One agent's maps of :data:`MAP_METRICS` (those with values); False if none."""
    from matplotlib.colors import Normalize

    panels = []
    for metric in MAP_METRICS:
        values, outside, _ = _grid(axes, rows, "mean", agent, metric)
        if np.isfinite(values).any():
            panels.append((metric, values, outside))
    if not panels:
        return False
    fig, subplots = figure(figsize=(5.2 * len(panels), 4.6))
    axs = np.atleast_1d(subplots(1, len(panels)))
    for ax, (metric, values, outside) in zip(axs, panels, strict=False):
        fraction = metric_info(metric).kind == "fraction"
        norm = Normalize(0.0, 1.0) if fraction else Normalize(np.nanmin(values), np.nanmax(values))
        texts = np.vectorize(lambda v, m=metric: _fmt(v, m), otypes=[object])(values)
        _heatmap(fig, ax, axes, values, outside, "viridis" if fraction else "magma_r", norm,
                 metric_label(metric), texts)
        ax.set_title(f"{agent}: {metric_info(metric).label}", fontsize=10)
    n = max((r.n for r in rows if r.agent == agent and r.kind == "mean"), default=0)
    hatched = f"; {OUT_OF_PRIOR}" if any(o.any() for _, _, o in panels) else ""
    fig.suptitle(f"{agent}: mean over up to {n} paired episodes per cell{hatched}",
                 fontsize=10)
    save(fig, path)
    return True


def _difference_map(path: Path, axes: list[dict[str, Any]], agent: str, reference: str,
                    metric: str, rows: list[Row]) -> None:
    """Colour and label: the mean paired difference, in % of the reference's mean in the
    cell for a cost-like metric and in absolute terms (a difference of rates) for a 0/1
    outcome, on a linear diverging scale whose ends are the largest significant difference
    (the largest difference when none is significant): larger ones saturate. A framed cell
    with a star is significant; "underpowered" marks a cell whose paired episodes differ
    in fewer than ``MIN_PAIRS`` pairs, too few for any test to reach p < 0.05."""
    from matplotlib.colors import TwoSlopeNorm

    values, outside, found = _grid(axes, rows, "difference", agent, metric)
    fraction = metric_info(metric).kind == "fraction"
    if fraction:
        shown, unit = values, "difference of rates"
    else:
        base, _, _ = _grid(axes, rows, "mean", reference, metric)
        with np.errstate(divide="ignore", invalid="ignore"):
            shown = np.where(base > 0, 100.0 * values / base, math.nan)
        unit = f"% of {reference}'s mean"
    significant = [abs(shown[c]) for c, r in found.items() if r.significant and math.isfinite(shown[c])]
    finite = np.abs(shown[np.isfinite(shown)])
    bound = max(significant) if significant else (float(finite.max()) if finite.size else 1.0)
    bound = bound if bound > 0 else 1.0
    norm = TwoSlopeNorm(vcenter=0.0, vmin=-bound, vmax=bound)
    texts, weak = difference_labels(shown, found, fraction)
    fig, subplots = figure(figsize=(7.6, 6.2))
    ax = subplots()
    # blue: better for the agent (a lower cost, a higher rate)
    _heatmap(fig, ax, axes, np.clip(shown, -bound, bound), outside, "RdBu" if fraction else "RdBu_r",
             norm, f"mean paired difference [{unit}]", texts)
    for (iy, ix), r in found.items():
        if r.significant:
            ax.add_patch(_patch(ix, iy, fill=False, edgecolor="black", linewidth=1.6))
    n = max((r.n for r in found.values()), default=0)
    scale = ("colour scale ends: the largest significant difference" if significant
             else "no cell significant; colour scale ends: the largest difference")
    ax.set_title(f"{metric_info(metric).label}: {agent} minus {reference} (blue: better for "
                 f"{agent})\nframed *: Holm-adjusted paired Wilcoxon p < 0.05 over the "
                 f"{len(found)} cells\n{scale}\n{weak} of {len(found)} cells underpowered "
                 f"(< {MIN_PAIRS} differing pairs); up to {n} paired episodes per cell"
                 + (f"\n{OUT_OF_PRIOR}" if outside.any() else ""), fontsize=8)
    save(fig, path)


def difference_labels(shown: np.ndarray, found: dict[tuple[int, int], Row], fraction: bool
                      ) -> tuple[np.ndarray, int]:
    """The label of each cell of a difference map and how many cells are underpowered:
    the difference (``+0.24`` for a rate, ``+1.5%`` otherwise), ``*`` when significant, and
    a line "underpowered" for a cell whose paired episodes differ in fewer than
    ``MIN_PAIRS`` pairs."""
    texts = np.full(shown.shape, "", dtype=object)
    weak = 0
    for (iy, ix), r in found.items():
        if math.isfinite(shown[iy, ix]):
            text = f"{shown[iy, ix]:+.2f}" if fraction else f"{shown[iy, ix]:+.1f}%"
            texts[iy, ix] = text + ("*" if r.significant else "")
        if r.underpowered:
            weak += 1
            texts[iy, ix] += "\nunderpowered"
    return texts, weak


def _line_values(axis: dict[str, Any], rows: list[Row], kind: str, agent: str, metric: str
                 ) -> tuple[np.ndarray, ...]:
    key, order = axis["key"], axis["values"]
    found = sorted((order.index(r.values[key]), r) for r in rows
                   if r.kind == kind and r.agent == agent and r.metric == metric)
    x = np.array([i for i, _ in found], dtype=float)
    mean, low, high = (np.array([getattr(r, f) for _, r in found], dtype=float)
                       for f in ("mean", "ci_low", "ci_high"))
    inside = np.array([r.in_prior for _, r in found], dtype=bool)
    return x, mean, low, high, inside


def _line(ax: Any, x: np.ndarray, mean: np.ndarray, low: np.ndarray, high: np.ndarray,
          inside: np.ndarray, colour: str, label: str) -> None:
    ax.plot(x, mean, color=colour, label=label)
    ax.fill_between(x, low, high, color=colour, alpha=0.15, linewidth=0)
    ax.scatter(x[inside], mean[inside], color=colour, s=18, zorder=3)
    ax.scatter(x[~inside], mean[~inside], facecolor="white", edgecolor=colour, s=18, zorder=3)


def _x_axis(ax: Any, axis: dict[str, Any]) -> None:
    ax.set_xticks(np.arange(len(axis["values"])),
                  [f"{v:g}" if isinstance(v, float) else str(v) for v in axis["values"]])
    ax.set_xlabel(key_label(axis["key"]))


def _lines(path: Path, axis: dict[str, Any], agents: list[str], rows: list[Row]) -> None:
    fig, subplots = figure(figsize=(5.0 * len(MAP_METRICS), 4.2))
    axs = np.atleast_1d(subplots(1, len(MAP_METRICS)))
    for ax, metric in zip(axs, MAP_METRICS, strict=False):
        for agent in agents:
            x, mean, low, high, inside = _line_values(axis, rows, "mean", agent, metric)
            if np.isfinite(mean).any():
                _line(ax, x, mean, low, high, inside, color(agent), agent)
        _x_axis(ax, axis)
        ax.set_ylabel(metric_label(metric))
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=8)
    fig.suptitle("mean with 95% interval per swept value; open markers: theta* outside the "
                 "prior box", fontsize=10)
    save(fig, path)


def _difference_lines(path: Path, axis: dict[str, Any], learners: list[str], reference: str,
                      rows: list[Row]) -> None:
    fig, subplots = figure(figsize=(6.4, 4.4))
    ax = subplots()
    metric = DIFFERENCE_METRICS[0]
    for agent in learners:
        x, mean, low, high, inside = _line_values(axis, rows, "difference", agent, metric)
        _line(ax, x, mean, low, high, inside, color(agent), f"{agent} - {reference}")
        sig = [r.significant for r in sorted(
            (r for r in rows if r.kind == "difference" and r.agent == agent and r.metric == metric),
            key=lambda r: axis["values"].index(r.values[axis["key"]]))]
        ax.scatter(x[np.array(sig, dtype=bool)], mean[np.array(sig, dtype=bool)], marker="*",
                   s=90, color=color(agent), zorder=4)
    ax.axhline(0.0, color="0.4", linewidth=0.8)
    _x_axis(ax, axis)
    ax.set_ylabel(f"mean paired difference of {metric_label(metric)}")
    ax.set_title(f"learner minus {reference}, 95% interval; star: Holm-adjusted paired "
                 "Wilcoxon p < 0.05", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, path)
