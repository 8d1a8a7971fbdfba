"""How each agent's outcomes moved between two runs of the same preset (e.g. a committed
run and its regeneration at a newer commit).

The runs share their seeds, so episode i of an agent meets the same true theta and noise
in both: per agent it prints success and safety (k/n, old -> new) with McNemar's exact test
on the discordant episodes, the mean total cost of each run with its 95 % t-interval, and
the Wilcoxon signed-rank test of the paired costs. Each folder needs ``episodes.csv`` (the
committed run folders in docs/ keep it).

    python benchmarks/compare_runs.py OLD_FOLDER NEW_FOLDER
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import numpy as np
from scipy.stats import binomtest, t, wilcoxon


def read(folder: Path) -> dict[str, dict[int, dict[str, str]]]:
    """agent -> episode -> its row of ``episodes.csv``."""
    out: dict[str, dict[int, dict[str, str]]] = {}
    with (folder / "episodes.csv").open(newline="") as f:
        for row in csv.DictReader(f):
            out.setdefault(row["agent"], {})[int(row["episode"])] = row
    return out


def value(row: dict[str, str], key: str) -> float:
    text = row.get(key, "")
    return float(text) if text not in ("", None) else math.nan


def mean_interval(x: np.ndarray) -> str:
    if len(x) < 2:
        return f"{x.mean():.0f}"
    half = t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
    return f"{x.mean():.0f} [{x.mean() - half:.0f}, {x.mean() + half:.0f}]"


def rate(old: np.ndarray, new: np.ndarray) -> str:
    """``k/n -> k'/n (McNemar p)`` for paired 0/1 outcomes ("n/a" where a run lacks them)."""
    if np.isnan(old).any() or np.isnan(new).any():
        return "n/a"
    gained, lost = int(np.sum((old == 0) & (new == 1))), int(np.sum((old == 1) & (new == 0)))
    p = binomtest(gained, gained + lost).pvalue if gained + lost else 1.0
    return f"{int(old.sum())}/{len(old)} -> {int(new.sum())}/{len(new)} (p = {p:.2g})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    args = parser.parse_args()
    old, new = read(args.old), read(args.new)
    print(f"{'agent':<12} {'success':<26} {'safe':<26} {'cost old':<22} {'cost new':<22} "
          f"{'paired cost p':>13}")
    for agent in [a for a in old if a in new]:
        episodes = sorted(set(old[agent]) & set(new[agent]))
        o = {k: np.array([value(old[agent][e], k) for e in episodes]) for k in
             ("success", "safe", "total_cost")}
        n = {k: np.array([value(new[agent][e], k) for e in episodes]) for k in o}
        diff = n["total_cost"] - o["total_cost"]
        p = wilcoxon(diff).pvalue if np.any(diff != 0) else 1.0
        print(f"{agent:<12} {rate(o['success'], n['success']):<26} "
              f"{rate(o['safe'], n['safe']):<26} {mean_interval(o['total_cost']):<22} "
              f"{mean_interval(n['total_cost']):<22} {p:>13.2g}")


if __name__ == "__main__":
    main()
