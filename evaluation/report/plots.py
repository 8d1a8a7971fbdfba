"""The report's figures (PNG, matplotlib from the ``report`` extra).

Each function takes ready data and a path and writes one figure; nothing here reads the
results folder. The time-series figures take an :class:`AgentSeries` per agent, made one
trajectory at a time (:meth:`AgentSeries.add`), which keeps the series of an agent's first
:data:`FIGURE_EPISODES` episodes and counts over all of them: a report's memory does not
grow with the run's size. Agents keep
one colour and order in every figure (:mod:`riskmpc.evaluation.report.style`); the floor agent
(``random``) is drawn but does not set the scale; an axis is logarithmic when its values
span more than :data:`LOG_SPAN` (a factor of 100).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from riskmpc.evaluation.analysis.metrics import METRICS
from riskmpc.evaluation.analysis.summary import Stat
from riskmpc.evaluation.report.style import FLOOR_AGENTS, colors, ordered
from riskmpc.evaluation.results.trajectory import Trajectory

PANELS = ("total_cost", "tracking_error", "estimation_error", "violations")
OUTCOMES = ("success", "upright")
LOG_SPAN = 100.0


def figure(*args: Any, **kwargs: Any) -> tuple[Any, Any]:
    """A matplotlib ``Figure`` (constrained layout) and its ``subplots`` method; an
    ImportError naming the ``report`` extra without matplotlib."""
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ImportError("figures need the 'report' extra: pip install 'riskmpc[report]'") from exc
    fig = Figure(*args, **kwargs, layout="constrained")
    return fig, fig.subplots


def save(fig: Any, path: Path) -> None:
    """Write ``fig`` to the PNG ``path`` atomically (a temporary file, then a rename)."""
    tmp = Path(path).with_name(f".{Path(path).name}.tmp.png")
    fig.savefig(tmp, dpi=120)
    os.replace(tmp, path)


def _wants_log(values: np.ndarray) -> bool:
    """Whether the finite positive ``values`` span more than :data:`LOG_SPAN`."""
    v = values[np.isfinite(values) & (values > 0)]
    return v.size > 1 and float(v.max()) > LOG_SPAN * float(v.min())


def _scale_values(data: dict[str, np.ndarray]) -> np.ndarray:
    """The values that set an axis: those of the non-floor agents (all, if only floors)."""
    kept = [v for a, v in data.items() if a not in FLOOR_AGENTS and np.isfinite(v).any()]
    kept = kept or [v for v in data.values() if np.isfinite(v).any()]
    return np.concatenate(kept) if kept else np.array([])


def _distribution_panel(ax: Any, data: dict[str, np.ndarray], metric: str) -> None:
    """Box (quartiles, whiskers to 1.5 IQR) and every episode as a dot, per agent."""
    agents = list(data)
    tint = colors(agents)
    rng = np.random.default_rng(0)  # jitter only: the same picture every time
    scale = _scale_values(data)
    log = _wants_log(scale)
    for i, agent in enumerate(agents):
        v = data[agent][np.isfinite(data[agent])]
        if log and v.size and not np.any(v > 0):
            v = v[:0]
            note = "all 0"  # e.g. the oracle's estimation error: no place on a log axis
        else:
            v, note = (v[v > 0] if log else v), "n/a"
        if not v.size:
            ax.text(i, 0.5, note, ha="center", va="center", fontsize=8, rotation=90,
                    transform=ax.get_xaxis_transform())
            continue
        ax.boxplot([v], positions=[i], widths=0.55, showfliers=False, patch_artist=True,
                   boxprops={"facecolor": tint[agent], "alpha": 0.3},
                   medianprops={"color": "k"})
        ax.scatter(i + rng.uniform(-0.18, 0.18, v.size), v, s=9, color=tint[agent],
                   alpha=0.75, zorder=3, linewidths=0)
    if log:
        ax.set_yscale("log")
    finite = scale[np.isfinite(scale) & ((scale > 0) if log else True)]
    if finite.size:
        lo, hi = float(finite.min()), float(finite.max())
        if log:
            ax.set_ylim(lo / 1.5, hi * 1.5)
        else:
            pad = 0.08 * (hi - lo) or 0.5 * abs(hi) or 1.0
            ax.set_ylim(max(lo - pad, METRICS[metric].low), hi + pad)
        _mark_off_scale(ax, data, lo, hi)
    info = METRICS[metric]
    ax.set_title(info.label + (" (log)" if log else ""), fontsize=10)
    if info.unit:
        ax.set_ylabel(info.unit)
    counts = {int(np.isfinite(data[a]).sum()) for a in agents}
    names = agents if len(counts) == 1 else [f"{a} ({np.isfinite(data[a]).sum()})" for a in agents]
    ax.set_xticks(range(len(agents)), names, rotation=40, ha="right", fontsize=8)
    ax.grid(axis="y", alpha=0.3)


def _mark_off_scale(ax: Any, data: dict[str, np.ndarray], bottom: float, top: float) -> None:
    """Name the median of each floor agent whose median lies outside [bottom, top]."""
    tint = colors(list(data))
    for i, agent in enumerate(data):
        v = data[agent][np.isfinite(data[agent])]
        if agent in FLOOR_AGENTS and v.size and not bottom <= float(np.median(v)) <= top:
            ax.annotate(f"{agent}\noff scale\nmedian\n{float(np.median(v)):.4g}", (i, 0.5),
                        xycoords=ax.get_xaxis_transform(), ha="center", va="center", fontsize=7,
                        color=tint[agent],
                        bbox={"boxstyle": "round", "fc": "white", "ec": tint[agent]})


def plot_distributions(values: dict[str, dict[str, dict[int, float]]], path: Path,
                       episodes: set[int], metrics: tuple[str, ...] = PANELS) -> None:
    """The paper's four metrics per episode: box and strip plot per agent over the
    ``episodes`` (the common set), one panel per metric; ``values`` as
    :func:`~riskmpc.evaluation.analysis.summary.metric_values`."""
    agents = ordered(list(values))
    fig, subplots = figure(figsize=(3.4 * len(metrics), 4.0))
    axes = subplots(1, len(metrics), squeeze=False)[0]
    for ax, metric in zip(axes, metrics, strict=False):
        data = {a: np.array([x for e, x in values[a][metric].items() if e in episodes], dtype=float)
                for a in agents}
        _distribution_panel(ax, data, metric)
    floors = sorted(FLOOR_AGENTS & set(agents))
    fig.suptitle(f"per-episode values over {len(episodes)} common episodes (box: quartiles, "
                 "dots: episodes; in brackets: episodes with a value, where fewer)"
                 + (f"; {', '.join(floors)} does not set the scale" if floors else ""),
                 fontsize=10)
    save(fig, path)


def plot_outcomes(summary: dict[str, dict[str, Stat]], path: Path,
                  metrics: tuple[str, ...] = OUTCOMES) -> None:
    """Fraction of episodes per outcome (success, upright) per agent with its 95% Wilson
    interval, labelled k/n."""
    agents = ordered(list(summary))
    tint = colors(agents)
    fig, subplots = figure(figsize=(max(6.0, 0.9 * len(agents) + 2), 3.8))
    ax = subplots()
    markers, offsets = ("o", "s", "^"), np.linspace(-0.15, 0.15, len(metrics))
    for j, metric in enumerate(metrics):
        for i, agent in enumerate(agents):
            s = summary[agent][metric]
            if not s.n:
                continue
            x = i + offsets[j]
            err = [[s.mean - s.ci_low], [s.ci_high - s.mean]]
            ax.errorbar(x, s.mean, yerr=err, fmt=markers[j], color=tint[agent], capsize=3,
                        markersize=6, label=METRICS[metric].label if i == 0 else None,
                        mfc="white" if j else tint[agent])
            ax.annotate(f"{round(s.mean * s.n)}/{s.n}", (x, s.ci_low), xytext=(0, -4),
                        textcoords="offset points", ha="center", va="top", fontsize=6.5)
    ax.set_ylim(-0.12, 1.05)
    ax.set_xticks(range(len(agents)), agents, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("fraction of episodes")
    ax.set_title("outcomes with 95% Wilson intervals (label: episodes k/n)", fontsize=10)
    ax.legend(fontsize=8, loc="lower left")
    ax.grid(axis="y", alpha=0.3)
    save(fig, path)


#: episodes per agent the time-series figures draw (or take their bands over): the first
#: ones by episode index (the episodes' theta and noise are drawn independently, so these
#: are a random sample of the run's); the figures say when an agent has more
FIGURE_EPISODES = 1000


@dataclass
class AgentSeries:
    """What the time-series figures draw of one agent, built episode by episode: per
    episode (the first :data:`FIGURE_EPISODES` added) the pole angle ``q_k`` (T + 1,) [rad],
    the relative estimation error ``|theta_hat_k - theta_k| / theta_k`` (T, 2) and the
    ambiguity radius ``eps_k`` (T,); and over every episode added, their count and the
    states with ``|q| > pi``."""

    angle: list[NDArray[np.float64]] = field(default_factory=list)
    error: list[NDArray[np.float64]] = field(default_factory=list)
    radius: list[NDArray[np.float64]] = field(default_factory=list)
    episodes: int = 0
    violation_steps: int = 0

    def add(self, traj: Trajectory) -> None:
        """Count ``traj`` and, while fewer than :data:`FIGURE_EPISODES` are kept, keep its
        series (copies: the trajectory itself is not held)."""
        q = np.asarray(traj.states[:, 2], dtype=float)
        self.episodes += 1
        self.violation_steps += int((np.abs(q) > math.pi).sum())
        if len(self.angle) < FIGURE_EPISODES:
            with np.errstate(all="ignore"):
                self.error.append(np.abs(traj.estimate - traj.theta_path) / traj.theta_path)
            self.angle.append(q.copy())
            self.radius.append(np.array(traj.radius, dtype=float))

    @property
    def drawn(self) -> str:
        """``"n = N"``, or ``"n = N, the first M drawn"`` when not all are drawn."""
        cut = len(self.angle) < self.episodes
        return f"n = {self.episodes}" + (f", the first {len(self.angle)} drawn" if cut else "")


def _band(series: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median and 10/90% quantiles over axis 0 of ``series (episodes, T)``, NaN-aware."""
    with np.errstate(all="ignore"):
        return (np.nanmedian(series, axis=0), np.nanpercentile(series, 10, axis=0),
                np.nanpercentile(series, 90, axis=0))


def _stack(rows: list[NDArray[np.float64]]) -> np.ndarray:
    """``rows`` cut to the shortest, as one ``(episodes, T)`` array."""
    length = min(len(r) for r in rows)
    return np.array([r[:length] for r in rows], dtype=float)


#: episodes drawn bold in :func:`plot_angle` (the others thin): these, where they exist
HIGHLIGHTED = 3


def plot_angle(series: dict[str, AgentSeries], path: Path, dt: float) -> None:
    """q(t) of every episode per agent (up to :data:`FIGURE_EPISODES`), thin, with the
    first :data:`HIGHLIGHTED` episodes bold (a median of two-peaked runs is nobody's
    trajectory); the region of the angle constraint's violations (|q| > pi) shaded and
    their steps counted in the title (over every episode); upright (pi) dashed; step k at
    t = k dt."""
    agents = ordered(list(series))
    tint = colors(agents)
    cols = min(3, len(agents))
    rows = math.ceil(len(agents) / cols)
    fig, subplots = figure(figsize=(4.2 * cols, 3.0 * rows))
    axes = subplots(rows, cols, sharey=True, squeeze=False).ravel()
    for ax, agent in zip(axes, agents, strict=False):
        q = _stack(series[agent].angle)
        t = dt * np.arange(q.shape[1])
        for n, row in enumerate(q):
            bold = n < HIGHLIGHTED
            ax.plot(t, row, color=tint[agent], lw=1.3 if bold else 0.5,
                    alpha=0.95 if bold else 0.25, zorder=3 if bold else 2,
                    label="episodes 0-2 (bold), the others (thin)" if n == 0 else None)
        ax.axhspan(math.pi, max(math.pi, float(np.nanmax(q))) + 1.0, color="r", alpha=0.07,
                   lw=0, label="|q| > pi: a violation")
        ax.axhspan(min(-math.pi, float(np.nanmin(q))) - 1.0, -math.pi, color="r", alpha=0.07,
                   lw=0)
        ax.axhline(math.pi, color="k", ls="--", lw=0.8, label="pi (upright)")
        ax.axhline(-math.pi, color="k", ls=":", lw=0.8)
        ax.set_title(f"{agent}\n{series[agent].drawn}, {series[agent].violation_steps} "
                     "violation steps", fontsize=9)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("q [rad]")
        ax.grid(alpha=0.3)
    for ax in axes[len(agents):]:
        ax.set_visible(False)
    axes[0].legend(loc="lower right", fontsize=7)
    save(fig, path)


def plot_estimates(trajectories: dict[str, Trajectory], path: Path, dt: float,
                   episode: int) -> None:
    """Estimates of m and l over time with the credible box, against the truth, for one
    episode: one row per agent that reports an estimate, columns m and l."""
    agents = [a for a in ordered(list(trajectories))
              if np.isfinite(trajectories[a].estimate).any()]
    tint = colors(agents)
    rows = max(1, len(agents))
    fig, subplots = figure(figsize=(9, 1.9 * rows + 0.8))
    axes = subplots(rows, 2, sharex=True, squeeze=False)
    if not agents:
        axes[0, 0].text(0.5, 0.5, "no agent reports an estimate", ha="center",
                        transform=axes[0, 0].transAxes)
    for i, agent in enumerate(agents):
        traj = trajectories[agent]
        t = dt * np.arange(len(traj.estimate))  # the estimate step k acted on, at t = k dt
        for col, (name, unit) in enumerate((("m", "kg"), ("l", "m"))):
            ax = axes[i, col]
            if np.isfinite(traj.estimate_low[:, col]).any():
                ax.fill_between(t, traj.estimate_low[:, col], traj.estimate_high[:, col],
                                color=tint[agent], alpha=0.25, label="credible box")
            ax.plot(t, traj.estimate[:, col], color=tint[agent], label="estimate")
            ax.plot(t, traj.theta_path[:, col], color="k", ls="--", lw=1.0, label="true",
                    drawstyle="steps-pre")  # theta_path[k] holds during step k
            ax.set_ylabel(f"{agent}\n{name} [{unit}]")
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].set_title("pole mass m")
    axes[0, 1].set_title("pole length l")
    if agents:
        axes[0, 1].legend(fontsize=8, loc="upper right")
    fig.suptitle(f"parameter estimates and credible box, episode {episode}")
    save(fig, path)


def _band_panel(ax: Any, rows: dict[str, list[NDArray[np.float64]]], dt: float) -> bool:
    """Median and 10-90% band over episodes of ``rows[agent]`` (one ``(T,)`` series per
    episode) per agent that reports one, step k at t = k dt, on a log axis when the values
    span decades; whether anything was drawn."""
    tint = colors(list(rows))
    drawn = []
    for agent in ordered(list(rows)):
        series = _stack(rows[agent])
        if not np.isfinite(series).any() or not np.nanmax(series) > 0:
            continue  # nothing to draw (an oracle's zero error has no place on a log axis)
        med, lo, hi = _band(series)
        drawn.append(med)
        t = dt * np.arange(series.shape[1])
        ax.fill_between(t, lo, hi, color=tint[agent], alpha=0.12)
        ax.plot(t, med, color=tint[agent], label=agent)
    if drawn:
        ax.legend(fontsize=8)
        if _wants_log(np.concatenate(drawn)):
            ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.grid(alpha=0.3)
    return bool(drawn)


def _over(series: dict[str, AgentSeries]) -> str:
    """"episodes", or which of them a band is taken over when an agent's are cut."""
    if all(len(s.angle) == s.episodes for s in series.values()):
        return "episodes"
    return f"episodes (each agent's first {FIGURE_EPISODES})"


def plot_radius(series: dict[str, AgentSeries], path: Path, dt: float) -> None:
    """The ambiguity radius eps_k over time: median and 10-90% band over episodes."""
    fig, subplots = figure(figsize=(8, 4.2))
    ax = subplots()
    if not _band_panel(ax, {a: s.radius for a, s in series.items()}, dt):
        ax.text(0.5, 0.5, "no agent in this run plans over an ambiguity set",
                transform=ax.transAxes, ha="center")
    ax.set_ylabel("ambiguity radius eps_k")
    ax.set_title(f"ambiguity radius eps_k: median and 10-90% band over {_over(series)}")
    save(fig, path)


def plot_estimation_error(series: dict[str, AgentSeries], path: Path, dt: float) -> None:
    """Relative estimation error of each parameter, ``|m_hat_k - m_k| / m_k`` and
    ``|l_hat_k - l_k| / l_k`` (the estimate step k acted on, against the true theta of step
    k), median and 10-90% band over episodes, one panel each, log axis."""
    fig, subplots = figure(figsize=(11, 4.2))
    axes = subplots(1, 2, sharey=True, squeeze=False)[0]
    for col, (ax, name) in enumerate(zip(axes, ("pole mass m", "pole length l"), strict=True)):
        rows = {a: [e[:, col] for e in s.error] for a, s in series.items()}
        if not _band_panel(ax, rows, dt):
            ax.text(0.5, 0.5, "no agent reports an estimate", transform=ax.transAxes,
                    ha="center")
        ax.set_title(f"{name}: relative error", fontsize=10)
    axes[0].set_ylabel("|estimate - true| / true")
    fig.suptitle("relative estimation error per parameter: median and 10-90% band over "
                 f"{_over(series)}", fontsize=10)
    save(fig, path)
