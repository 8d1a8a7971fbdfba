"""The report's figures (PNG, matplotlib from the ``report`` extra).

Each function takes ready data and a path and writes one figure; nothing here reads the
results folder. ``trajectories`` arguments map an agent name to its episodes'
:class:`~riskmpc.evaluation.trajectory.Trajectory` objects, in episode order.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from riskmpc.evaluation.metrics import METRICS, estimation_errors
from riskmpc.evaluation.summary import Stat
from riskmpc.evaluation.trajectory import Trajectory

PANELS = ("total_cost", "tracking_error", "estimation_error", "violations")


def _figure(*args: Any, **kwargs: Any) -> tuple[Any, Any]:
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ImportError("figures need the 'report' extra: pip install 'riskmpc[report]'") from exc
    fig = Figure(*args, **kwargs, layout="constrained")
    return fig, fig.subplots


def _colors(agents: list[str]) -> dict[str, Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {a: cmap(i % 10) for i, a in enumerate(agents)}


def _save(fig: Any, path: Path) -> None:
    tmp = Path(path).with_name(f".{Path(path).name}.tmp.png")
    fig.savefig(tmp, dpi=120)
    os.replace(tmp, path)


def plot_metrics(summary: dict[str, dict[str, Stat]], path: Path, n_episodes: int) -> None:
    """The paper's four-panel figure: mean of each metric per agent, 1-std error bars."""
    agents = list(summary)
    colors = _colors(agents)
    fig, subplots = _figure(figsize=(3.2 * len(PANELS), 3.6))
    axes = subplots(1, len(PANELS))
    for ax, metric in zip(axes, PANELS):
        means = [summary[a][metric].mean for a in agents]
        stds = [summary[a][metric].std for a in agents]
        x = np.arange(len(agents))
        ax.bar(x, np.nan_to_num(means), yerr=np.nan_to_num(stds), capsize=4,
               color=[colors[a] for a in agents])
        for xi, m in zip(x, means):
            if not math.isfinite(m):
                ax.text(xi, 0, "n/a", ha="center", va="bottom", fontsize=8)
        info = METRICS[metric]
        ax.set_title(info.label)
        if info.unit:
            ax.set_ylabel(info.unit)
        ax.set_xticks(x, agents, rotation=35, ha="right")
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"mean +- 1 std over {n_episodes} episodes")
    _save(fig, path)


def _band(series: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median and 10/90% quantiles over axis 0 of ``series (episodes, T)``, NaN-aware."""
    with np.errstate(all="ignore"):
        return (np.nanmedian(series, axis=0), np.nanpercentile(series, 10, axis=0),
                np.nanpercentile(series, 90, axis=0))


def _stack(trajs: list[Trajectory], values: Any) -> np.ndarray:
    length = min(len(values(t)) for t in trajs)
    return np.array([values(t)[:length] for t in trajs], dtype=float)


def plot_angle(trajectories: dict[str, list[Trajectory]], path: Path, dt: float) -> None:
    """q(t) per agent: median and 10-90% band over episodes, upright (pi) and the
    constraint |q| = pi dashed."""
    agents = list(trajectories)
    colors = _colors(agents)
    cols = min(3, len(agents))
    rows = math.ceil(len(agents) / cols)
    fig, subplots = _figure(figsize=(4.2 * cols, 3.0 * rows))
    axes = subplots(rows, cols, sharey=True, squeeze=False).ravel()
    for ax, agent in zip(axes, agents):
        q = _stack(trajectories[agent], lambda t: t.states[:, 2])
        med, lo, hi = _band(q)
        t = dt * np.arange(q.shape[1])
        ax.fill_between(t, lo, hi, color=colors[agent], alpha=0.25, label="10-90%")
        ax.plot(t, med, color=colors[agent], label="median")
        ax.axhline(math.pi, color="k", ls="--", lw=0.8, label="pi (upright)")
        ax.axhline(-math.pi, color="k", ls=":", lw=0.8)
        ax.set_title(f"{agent} (n = {q.shape[0]})")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("q [rad]")
        ax.grid(alpha=0.3)
    for ax in axes[len(agents):]:
        ax.set_visible(False)
    axes[0].legend(loc="lower right", fontsize=8)
    _save(fig, path)


def plot_estimates(trajectories: dict[str, Trajectory], path: Path, dt: float,
                   episode: int) -> None:
    """Estimates of m and l over time with the credible box, against the truth, for one
    episode: one row per agent that reports an estimate, columns m and l."""
    colors = _colors(list(trajectories))
    agents = [a for a, t in trajectories.items() if np.isfinite(t.estimate).any()]
    rows = max(1, len(agents))
    fig, subplots = _figure(figsize=(9, 1.9 * rows + 0.8))
    axes = subplots(rows, 2, sharex=True, squeeze=False)
    if not agents:
        axes[0, 0].text(0.5, 0.5, "no agent reports an estimate", ha="center",
                        transform=axes[0, 0].transAxes)
    for i, agent in enumerate(agents):
        traj = trajectories[agent]
        t = dt * np.arange(1, len(traj.estimate) + 1)
        for col, (name, unit) in enumerate((("m", "kg"), ("l", "m"))):
            ax = axes[i, col]
            if np.isfinite(traj.estimate_low[:, col]).any():
                ax.fill_between(t, traj.estimate_low[:, col], traj.estimate_high[:, col],
                                color=colors[agent], alpha=0.25, label="credible box")
            ax.plot(t, traj.estimate[:, col], color=colors[agent], label="estimate")
            ax.axhline(traj.theta_true[col], color="k", ls="--", lw=1.0, label="true")
            ax.set_ylabel(f"{agent}\n{name} [{unit}]")
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].set_title("pole mass m")
    axes[0, 1].set_title("pole length l")
    if agents:
        axes[0, 1].legend(fontsize=8, loc="upper right")
    fig.suptitle(f"parameter estimates and credible box, episode {episode}")
    _save(fig, path)


def plot_over_time(trajectories: dict[str, list[Trajectory]], path: Path, dt: float,
                   quantity: str) -> None:
    """Median and 10-90% band over episodes of ``quantity`` per agent that reports it:
    ``"radius"`` (ambiguity radius eps_k) or ``"estimation_error"`` (||theta_hat - theta*||)."""
    getters = {"radius": (lambda t: t.radius, "ambiguity radius eps_k"),
               "estimation_error": (estimation_errors, "estimation error ||theta_hat - theta*||")}
    values, label = getters[quantity]
    colors = _colors(list(trajectories))
    fig, subplots = _figure(figsize=(8, 4.2))
    ax = subplots()
    shown = 0
    for agent, trajs in trajectories.items():
        series = _stack(trajs, values)
        if not np.isfinite(series).any():
            continue
        med, lo, hi = _band(series)
        t = dt * np.arange(1, series.shape[1] + 1)
        ax.fill_between(t, lo, hi, color=colors[agent], alpha=0.2)
        ax.plot(t, med, color=colors[agent], label=agent)
        shown += 1
    if shown:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, f"no agent reports {quantity}", transform=ax.transAxes, ha="center")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(label)
    ax.set_title(f"{label}: median and 10-90% band over episodes")
    ax.grid(alpha=0.3)
    _save(fig, path)
