"""The tables of docs/results.md and README.md, printed from committed run folders.

``summary`` prints a run's headline table (mean and 95 % interval of each metric per agent,
k/n for the outcomes) from its ``summary.csv``; ``claims`` prints the claim-by-claim
verdicts (with their stability) of one or more runs side by side, from their
``report.md``.

    python benchmarks/results_tables.py summary docs/default-run [--best] [--safe]
    python benchmarks/results_tables.py claims docs/default-run docs/prior-run docs/safe-run
"""

from __future__ import annotations

import argparse
import csv
import re
from pathlib import Path

#: (summary.csv metric, column title, decimals); None decimals: an outcome shown as k/n
COLUMNS = (("total_cost", "total cost", 0), ("tracking_error", "tracking error [rad^2]", 2),
           ("estimation_error", "estimation error (final)", 4),
           ("violations", "angle violations [steps]", 1), ("success", "success (0.2 rad)", None),
           ("upright", "upright (0.5 rad)", None), ("oracle_ratio", "cost / oracle", 3))


BEST = ("best_ratio", "cost / episode's best", 3)
SAFE = ("safe", "safe", None)


def summary_table(folder: Path, columns: tuple = COLUMNS) -> str:
    """The headline table of the run in ``folder`` (README's adds :data:`BEST`)."""
    rows: dict[str, dict[str, dict[str, str]]] = {}
    with (folder / "summary.csv").open(newline="") as f:
        for row in csv.DictReader(f):
            rows.setdefault(row["agent"], {})[row["metric"]] = row
    lines = ["| agent | " + " | ".join(title for _, title, _ in columns) + " |",
             "|---|" + "---|" * len(columns)]
    for agent, metrics in rows.items():
        cells = []
        for metric, _, decimals in columns:
            m = metrics.get(metric)
            if m is None or m["n"] in ("", "0") or m["mean"] in ("", "nan"):
                cells.append("n/a")
                continue
            mean, low, high, n = float(m["mean"]), float(m["ci95_low"]), float(m["ci95_high"]), int(m["n"])
            if decimals is None:
                cells.append(f"{round(mean * n)}/{n} [{low:.2f}, {high:.2f}]")
            else:
                cells.append(f"{mean:.{decimals}f} [{low:.{decimals}f}, {high:.{decimals}f}]")
        lines.append(f"| `{agent}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)


_VERDICT = re.compile(r"^\| (?P<claim>\d+[ab]?\. [^|]+?) \| \*\*(?P<verdict>[^*]+)\*\* \|")


def claims(folder: Path) -> dict[str, str]:
    """claim -> its verdict (with stability), from the run's ``report.md``."""
    out = {}
    for line in (folder / "report.md").read_text(encoding="utf-8").splitlines():
        match = _VERDICT.match(line)
        if match:
            out[match["claim"]] = match["verdict"]
    return out


def claims_table(folders: list[Path]) -> str:
    verdicts = [claims(f) for f in folders]
    lines = ["| claim (paper, Section 7) | " + " | ".join(f.name for f in folders) + " |",
             "|---|" + "---|" * len(folders)]
    for claim in verdicts[0]:
        lines.append(f"| {claim} | " + " | ".join(v.get(claim, "n/a") for v in verdicts) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("table", choices=("summary", "claims"))
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--best", action="store_true", help="summary: add cost / episode's best")
    parser.add_argument("--safe", action="store_true", help="summary: add safe (a track run)")
    args = parser.parse_args()
    if args.table == "summary":
        columns = (*COLUMNS[:-1], SAFE, COLUMNS[-1]) if args.safe else COLUMNS
        columns = (*columns, BEST) if args.best else columns
        print("\n\n".join(summary_table(f, columns) for f in args.folders))
    else:
        print(claims_table(args.folders))


if __name__ == "__main__":
    main()
