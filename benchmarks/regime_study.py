"""The regime study's verdict: where not knowing theta costs safety or success, and which
learner pays least (docs/regime-study.md).

For every cell of one or more sweep folders (``riskmpc sweep``) and every learner it
prints, against the oracle and against ``nominal`` on the paired episodes:

- ``safe`` and ``success`` rates with their difference (learner - other) and an exact
  one-sided sign test on the discordant pairs (McNemar), Holm-adjusted over the cells of
  each (learner, metric, other) family;
- the paired median cost ratio to nominal;
- whether the cell *separates*: the oracle safe in >= 90 % of its episodes and nominal in
  < 80 %; and whether the cell has the power to reach p < 0.05 (enough discordant pairs).

Usage::

    python benchmarks/regime_study.py SWEEP_DIR [SWEEP_DIR ...] [--csv OUT.csv] [--markdown]

``--markdown`` prints instead the table of docs/regime-study.md: per cell the oracle's,
nominal's and the risk-averse forms' safe / success rates, marked **S+** (safer than
nominal), **W+** (succeeds more than nominal) and **W-o** (succeeds less than the oracle),
Holm over the cells, and risk-averse's paired median cost ratio to nominal.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy.stats import binomtest

from riskmpc.evaluation.analysis.statistics import holm, mean_interval
from riskmpc.evaluation.analysis.summary import common_episodes, metric_values, oracle_agent
from riskmpc.evaluation.results.store import ResultsStore

ALPHA = 0.05
SEPARATES = (0.9, 0.8)  # the oracle safe in >= 90 %, nominal in < 80 %


def min_discordant(alpha: float = ALPHA) -> int:
    """The fewest discordant pairs an exact one-sided sign test needs to reach ``alpha``
    (all of them in one direction): 5 for 0.05."""
    n = 1
    while 0.5 ** n >= alpha:
        n += 1
    return n


def sign_test(x: np.ndarray, y: np.ndarray) -> tuple[float, int]:
    """One-sided exact p of ``x > y`` on paired 0/1 outcomes and the discordant count."""
    better, worse = int(np.sum((x > 0.5) & (y < 0.5))), int(np.sum((x < 0.5) & (y > 0.5)))
    n = better + worse
    return (binomtest(better, n, 0.5, alternative="greater").pvalue if n else 1.0), n


def cell_rows(folder: Path) -> list[dict]:
    index = json.loads((folder / "sweep.json").read_text(encoding="utf-8"))
    rows = []
    for cell in index["cells"]:
        root = folder / "cells" / cell["name"]
        if not (root / "config.json").is_file():
            continue
        store = ResultsStore.open(root)
        agents = list(store.config["agents"])
        records = store.records()
        values = metric_values(records, agents)
        common = sorted(common_episodes(values))
        oracle = oracle_agent(records, agents)

        def arr(agent: str, metric: str, values=values, common=common) -> np.ndarray:
            return np.array([values[agent][metric][e] for e in common])

        for agent in agents:
            row = {"sweep": folder.name, "cell": cell["name"], **{k.split(".")[-1]: v for k, v in
                                                                  cell["values"].items()},
                   "agent": agent, "n": len(common)}
            for metric in ("safe", "success", "total_cost", "early_violations", "ambiguity_coverage"):
                row[metric] = float(np.nanmean(arr(agent, metric))) if common else math.nan
            if "nominal" in agents and agent != "nominal":
                ratio = arr(agent, "total_cost") / arr("nominal", "total_cost")
                row["cost_ratio_nominal"] = float(np.median(ratio))
            for other in ("nominal", oracle):
                if other is None or other == agent or other not in agents:
                    continue
                tag = "oracle" if other == oracle else other
                for metric in ("safe", "success"):
                    a, b = arr(agent, metric), arr(other, metric)
                    row[f"{metric}_minus_{tag}"] = float(np.mean(a - b))
                    ci = mean_interval(a - b, "continuous", -1.0, 1.0)
                    row[f"{metric}_minus_{tag}_ci"] = f"[{ci.low:+.2f}, {ci.high:+.2f}]"
                    # learner better than the other (vs nominal) / the other better (vs oracle)
                    p, n = sign_test(a, b) if tag == "nominal" else sign_test(b, a)
                    row[f"p_{metric}_{tag}"], row[f"discordant_{metric}_{tag}"] = p, n
            if oracle is not None and "nominal" in agents:
                row["separates"] = bool(np.mean(arr(oracle, "safe")) >= SEPARATES[0]
                                        and np.mean(arr("nominal", "safe")) < SEPARATES[1])
            rows.append(row)
    return rows


def with_holm(rows: list[dict]) -> None:
    """``p_holm_*`` beside every ``p_*``: Holm over the cells of each (agent, key)."""
    keys = sorted({k for r in rows for k in r if k.startswith("p_")})
    for key in keys:
        for agent in sorted({r["agent"] for r in rows}):
            members = [r for r in rows if r["agent"] == agent and key in r]
            for r, p in zip(members, holm([r[key] for r in members]), strict=True):
                r[key.replace("p_", "p_holm_", 1)] = p


TABLE_AGENTS = ("oracle", "nominal", "risk-averse", "ra-paper", "ra-backoff")


def markdown(rows: list[dict]) -> str:
    """The per-cell table of docs/regime-study.md (see the module docstring)."""
    lines = ["| sweep | cell | " + " | ".join(f"{a} safe / success" for a in TABLE_AGENTS)
             + " | risk-averse cost / nominal (median) |",
             "|---|---|" + "---|" * (len(TABLE_AGENTS) + 1)]
    for sweep, cell in sorted({(r["sweep"], r["cell"]) for r in rows}):
        members = {r["agent"]: r for r in rows if r["cell"] == cell and r["sweep"] == sweep}
        any_row = next(iter(members.values()))
        label = " ".join(f"{k.replace('_', ' ')}={any_row[k]:g}" for k in any_row
                         if k in ("track_limit", "noise_std", "force_limit"))
        entries = []
        for agent in TABLE_AGENTS:
            r = members.get(agent)
            if r is None:
                entries.append("n/a")
                continue
            marks = [mark for key, mark in (("p_holm_safe_nominal", "S+"),
                                             ("p_holm_success_nominal", "W+"),
                                             ("p_holm_success_oracle", "W-o"))
                     if r.get(key, 1.0) < ALPHA]
            entries.append(f"{r['safe']:.2f} / {r['success']:.2f}"
                           + (f" **{' '.join(marks)}**" if marks else ""))
        ratio = members.get("risk-averse", {}).get("cost_ratio_nominal", math.nan)
        lines.append(f"| {sweep} | {label} | " + " | ".join(entries) + f" | {ratio:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--csv", type=Path)
    parser.add_argument("--markdown", action="store_true", help="print the docs' table")
    args = parser.parse_args(argv)
    rows = [r for folder in args.folders for r in cell_rows(folder)]
    with_holm(rows)
    if args.markdown:
        print(markdown(rows))
        return 0
    need = min_discordant()
    cells = sorted({(r["sweep"], r["cell"]) for r in rows})
    for sweep, cell in cells:
        members = [r for r in rows if r["cell"] == cell and r["sweep"] == sweep]
        sep = members[0].get("separates")
        print(f"\n{sweep}/{cell} (n = {members[0]['n']}){'  SEPARATES' if sep else ''}")
        for r in members:
            marks = []
            for key, word in (("p_holm_safe_nominal", "safer than nominal"),
                              ("p_holm_success_nominal", "succeeds more than nominal"),
                              ("p_holm_safe_oracle", "less safe than the oracle"),
                              ("p_holm_success_oracle", "succeeds less than the oracle")):
                if key in r and r[key] < ALPHA:
                    metric, other = key.split("_")[2], key.split("_")[3]
                    diff = f"{metric}_minus_{other}"
                    marks.append(f"{word} by {r[diff]:+.2f} {r[diff + '_ci']} (p_holm = {r[key]:.3g})")
                disc = r.get(key.replace("p_holm_", "discordant_"))
                if disc is not None and disc < need and "nominal" in key and r["agent"] != "nominal":
                    marks.append(f"underpowered for {key.split('_')[2]} ({disc} discordant pairs)")
            ratio = r.get("cost_ratio_nominal")
            print(f"  {r['agent']:<12} safe {r['safe']:.2f}  success {r['success']:.2f}  cost "
                  f"{r['total_cost']:9.0f}" + (f"  x nominal {ratio:.3f}" if ratio else "")
                  + f"  early viol {r['early_violations']:.2f}" + ("; " + "; ".join(marks) if marks else ""))
    if args.csv:
        keys = sorted({k for r in rows for k in r}, key=lambda k: (k not in ("sweep", "cell", "agent"), k))
        with args.csv.open("w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=keys)
            writer.writeheader()
            writer.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
