"""Throughput, overhead and memory of ``riskmpc evaluate`` (issue 6 outcomes).

For 1 and 2 worker processes (process backend) it runs a preset into a temporary folder
and prints, as medians over ``--repeats``:

- episodes/minute of the run (wall time of :func:`riskmpc.evaluation.run.runner.evaluate`,
  each run in a fresh process, fork server and worker start-up included);
- harness overhead = 1 - (sum over episodes of the time in ``agent.act`` and
  ``env.step``) / (workers * wall): everything else (agent construction, recording,
  pickling, writing, scheduling) as a share of the CPU capacity the run had;
- in-episode overhead = the same against the summed per-episode wall time in the workers
  (what the episode loop itself costs, without idle workers or the parent);
- peak RSS of the run's process plus all its child processes (sampled every 50 ms with
  psutil, else the largest child's ``ru_maxrss``);
- the time of the report (``write_report``: tables and figures), separately.

    OMP_NUM_THREADS=1 python benchmarks/bench_harness.py                 # default preset
    python benchmarks/bench_harness.py --agents random --episodes 20 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import resource
import statistics
import tempfile
import threading
import time
from pathlib import Path

from riskmpc.evaluation.config.presets import load_run_config
from riskmpc.evaluation.report.report import write_report
from riskmpc.evaluation.results.store import ResultsStore
from riskmpc.evaluation.run.runner import evaluate


class PeakMemory:
    """Peak summed RSS [bytes] of process ``pid`` (default: this one) and all its
    descendants while active."""

    def __init__(self, pid: int | None = None, interval: float = 0.05) -> None:
        self.interval, self.peak, self._pid = interval, 0, pid
        self._stop = threading.Event()
        try:
            import psutil
        except ImportError:
            self._me = None
        else:
            self._me = psutil.Process(pid)

    def _sample(self) -> int:
        total = self._me.memory_info().rss
        for child in self._me.children(recursive=True):
            try:
                total += child.memory_info().rss
            except Exception:  # a child that just exited
                pass
        return total

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self._sample())
            self._stop.wait(self.interval)

    def __enter__(self) -> PeakMemory:
        if self._me is not None:
            self._thread = threading.Thread(target=self._loop, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._me is not None:
            self._stop.set()
            self._thread.join()
        else:  # max RSS of the largest finished child (+ this process), in KiB on Linux
            own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss if self._pid is None else 0
            kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
            self.peak = 1024 * (own + kids)


def timed_evaluate(config, out: Path, workers: int) -> None:
    """The child process of :func:`one_run`: one ``evaluate`` into ``out``, its wall time
    and counts written to ``out/bench.json``."""
    start = time.perf_counter()
    result = evaluate(config, out, backend="process", workers=workers, progress=False,
                      log=lambda msg: None)
    wall = time.perf_counter() - start
    (out / "bench.json").write_text(json.dumps({"wall_s": wall, "ran": result.ran,
                                                "failed": result.failed}))


def one_run(config, workers: int) -> dict[str, float]:
    """One run in a fresh process, as ``riskmpc evaluate`` runs: it starts its own fork
    server and workers (a process that ran ``evaluate`` before keeps its fork server,
    which would hide that start-up)."""
    with tempfile.TemporaryDirectory(prefix="bench-harness-") as tmp:
        out = Path(tmp) / "run"
        child = multiprocessing.get_context("spawn").Process(
            target=timed_evaluate, args=(config, out, workers))
        child.start()
        with PeakMemory(child.pid) as memory:  # the run's processes, not this one
            child.join()
        if child.exitcode != 0:
            raise SystemExit(f"the benchmark run failed (exit code {child.exitcode})")
        timing = json.loads((out / "bench.json").read_text())
        wall = timing["wall_s"]
        store = ResultsStore.open(out)
        busy = episode_wall = 0.0
        for rec in store.records():
            episode_wall += rec["wall_time"]
            if rec["status"] == "ok":
                traj = store.trajectory(rec)
                busy += float(traj.act_time.sum() + traj.step_time.sum())
        start = time.perf_counter()
        write_report(out)
        report = time.perf_counter() - start
    return {"episodes": timing["ran"], "failed": timing["failed"], "wall_s": wall,
            "episodes_per_min": 60 * timing["ran"] / wall,
            "overhead": 1 - busy / (workers * wall),
            "in_episode_overhead": 1 - busy / episode_wall,
            "peak_rss_mib": memory.peak / 2 ** 20, "report_s": report}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("preset", nargs="?", default="default")
    parser.add_argument("--agents", default=None, help="comma-separated agents (default: preset's)")
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    agents = args.agents.split(",") if args.agents else None
    config, _ = load_run_config(args.preset, agents=agents, episodes=args.episodes)
    print(f"preset {config.name}: agents {list(config.agents)}, {config.episodes} episodes "
          f"each, {len(config.agents) * config.episodes} per run; median of {args.repeats} "
          f"repeat(s); cores available: {len(os.sched_getaffinity(0))}")
    header = ("workers", "episodes", "failed", "wall_s", "episodes_per_min", "overhead",
              "in_episode_overhead", "peak_rss_mib", "report_s")
    print("  ".join(f"{h:>19}" if i else f"{h:>7}" for i, h in enumerate(header)))
    rows = {}
    for workers in args.workers:
        runs = [one_run(config, workers) for _ in range(args.repeats)]
        row = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        rows[workers] = row
        print(f"{workers:>7}  " + "  ".join(f"{row[k]:>19.4g}" for k in header[1:]))
    if 1 in rows and len(rows) > 1:
        for workers, row in rows.items():
            if workers != 1:
                print(f"speed-up of {workers} workers over 1: "
                      f"{row['episodes_per_min'] / rows[1]['episodes_per_min']:.2f}x")


if __name__ == "__main__":
    main()
