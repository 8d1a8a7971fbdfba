"""Wall time, episodes/s and parent memory of ``riskmpc sweep`` over (m, l) of the prior.

Each run is a fresh ``riskmpc sweep default --grid env.params.m=0.05:0.5:N --grid
env.params.l=0.25:1:N`` process (report and figures included) into a temporary folder;
the parent's resident memory (VmRSS, Linux) is sampled every 0.5 s. Runs alternate
between the settings (``--workers 1,2``, ``--backends process,dask``: the dask backend
starts a local cluster of that many worker processes), so ratios within one repeat are
measured under the same load. Prints one JSON line per run and the per-setting medians::

    python benchmarks/bench_sweep.py --grid 6 --episodes 20            # the 6 x 6 study
    python benchmarks/bench_sweep.py --grid 2 --episodes 4 --agents nominal,risk-averse \\
        --workers 1,2 --backends process,dask --repeats 3             # scaling
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def parent_rss_kb(pid: int) -> int | None:
    """VmRSS [kB] of process ``pid`` (None once it is gone or off Linux)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def steady_rate(finished: list[float]) -> float:
    """Episodes/s between the 10th and the 90th percentile of the episodes' finish times
    (their trajectory files' mtimes): without the start-up, the tail and the report."""
    if len(finished) < 10:
        return math.nan
    lo, hi = len(finished) // 10, len(finished) * 9 // 10
    span = finished[hi] - finished[lo]
    return (hi - lo) / span if span > 0 else math.nan


def run_once(args: argparse.Namespace, backend: str, workers: int) -> dict:
    """One sweep; its wall time [s], episodes/s and the parent's RSS samples [MB]."""
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        n = args.grid
        command = [str(Path(sys.executable).with_name("riskmpc")), "sweep", "default",
                   "--grid", f"env.params.m=0.05:0.5:{n}", "--grid", f"env.params.l=0.25:1:{n}",
                   "--episodes", str(args.episodes), "--backend", backend, "--workers",
                   str(workers), "--no-progress", "--out", f"{tmp}/sweep"]
        if args.agents:
            command += ["--agents", args.agents]
        start = time.perf_counter()
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True)
        samples = []
        while process.poll() is None:
            rss = parent_rss_kb(process.pid)
            if rss is not None:
                samples.append(rss / 1024)
            time.sleep(0.5)
        wall = time.perf_counter() - start
        out, err = process.communicate()
        if process.returncode != 0:
            raise SystemExit(f"sweep failed ({process.returncode}): {err[-2000:]}")
        episodes = sum(p.read_text().count("\n")
                       for p in Path(f"{tmp}/sweep/cells").glob("*/results.jsonl"))
        steady = steady_rate(sorted(p.stat().st_mtime for p in
                                    Path(f"{tmp}/sweep/cells").glob("*/trajectories/*/*.npz")))
    # growth: the peak after start-up (the first 10 % of the samples) over its start
    settled = samples[max(1, len(samples) // 10)] if len(samples) > 2 else math.nan
    return {"backend": backend, "workers": workers, "episodes": episodes, "wall_s": wall,
            "episodes_per_s": episodes / wall, "steady_episodes_per_s": steady,
            "rss_settled_mb": settled,
            "rss_peak_mb": max(samples) if samples else math.nan,
            "load_average": os.getloadavg()[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=6, help="values per axis")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per cell")
    parser.add_argument("--agents", default=None, help="default: every default agent")
    parser.add_argument("--workers", default="2", help="comma-separated worker counts")
    parser.add_argument("--backends", default="process", help="comma-separated backends")
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    runs = []
    for _ in range(args.repeats):
        for backend in args.backends.split(","):
            for workers in (int(w) for w in args.workers.split(",")):
                runs.append(run_once(args, backend, workers))
                print(json.dumps(runs[-1]), flush=True)
    counts = [int(w) for w in args.workers.split(",")]
    for backend in args.backends.split(","):
        mine = [r for r in runs if r["backend"] == backend]
        for key in ("episodes_per_s", "steady_episodes_per_s"):
            rates = {w: statistics.median(r[key] for r in mine if r["workers"] == w)
                     for w in counts}
            line = f"{backend} {key}: median by workers {rates}"
            if len(counts) == 2:  # the ratio within each repeat (same load), then its median
                per = [b[key] / a[key] for a, b in zip(mine[0::2], mine[1::2], strict=False)]
                line += (f"; {counts[1]}/{counts[0]} ratios {[round(x, 2) for x in per]}, "
                         f"median {statistics.median(per):.2f}")
            print(line)

if __name__ == "__main__":
    main()
