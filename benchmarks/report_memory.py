"""Peak memory of ``riskmpc report`` and ``riskmpc replay`` against the size of what they read.

    python benchmarks/report_memory.py                          # 1,000 and 10,000 episodes
    python benchmarks/report_memory.py --episodes 1000 10000 --replay-steps 500 4000

For each count N of ``--episodes`` it makes a run of N ``random`` episodes of the default
task (100 steps; ``riskmpc evaluate``, no report) in a temporary folder, then runs
``riskmpc report`` on it (figures included) in a child process and prints two peaks and
its wall time: the largest single process's resident memory (``os.wait4``'s
``ru_maxrss``, which covers the child and the processes it waited for) and the peak of the
resident memory of the child and all its descendants together (``/proc``, sampled every
0.1 s; Linux only). The report draws its figures and bootstraps in ``--workers``
processes (default: the command's own, the number of cores), so the second is what the
machine must hold. For each count T
of ``--replay-steps`` it makes one ``random`` episode of T steps and replays it to a GIF,
with the same figures. The report streams trajectories and bounds its bootstrap (see
``riskmpc.evaluation.report.plots.FIGURE_EPISODES`` and
``riskmpc.evaluation.analysis.statistics.BOOTSTRAP_BATCH_VALUES``) and the replay writes
frame by frame, so neither peak should grow with N or T beyond the records themselves.
``--keep DIR`` keeps the runs there (and reuses those already made).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RISKMPC = [sys.executable, "-m", "riskmpc.evaluation.cli"]


def tree_rss_kb(root: int) -> int:
    """Resident memory [kB] of process ``root`` and all its descendants now (``/proc``)."""
    parent, rss = {}, {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            status = (entry / "status").read_text()
        except OSError:  # gone meanwhile
            continue
        fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
        pid = int(entry.name)
        parent[pid] = int(fields.get("PPid", "0"))
        rss[pid] = int(fields.get("VmRSS", "0 kB").split()[0])
    total, stack = 0, [root]
    while stack:
        pid = stack.pop()
        total += rss.get(pid, 0)
        stack += [child for child, ppid in parent.items() if ppid == pid]
    return total


def peak_of(args: list[str], cwd: Path) -> tuple[float, float, float, int]:
    """``(largest process's peak RSS [MB], peak RSS of the process tree [MB], wall time
    [s], exit code)`` of ``riskmpc *args`` in a child."""
    start = time.perf_counter()
    proc = subprocess.Popen([*RISKMPC, *args], cwd=cwd, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    tree = 0
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        tree = max(tree, tree_rss_kb(proc.pid))
        time.sleep(0.1)
    proc.returncode = code = os.waitstatus_to_exitcode(status)
    if code != 0:
        sys.exit(f"riskmpc {' '.join(args)} failed with exit code {code}")
    return usage.ru_maxrss / 1024, tree / 1024, time.perf_counter() - start, code


def make_run(work: Path, name: str, preset: str) -> Path:
    """The run ``work/name`` of ``preset`` (a TOML text), made unless it is there."""
    out = work / name
    if not (out / "results.jsonl").is_file():
        shutil.rmtree(out, ignore_errors=True)
        (work / f"{name}.toml").write_text(preset)  # its own report: no figures
        subprocess.run([*RISKMPC, "evaluate", f"{name}.toml", "--out", name, "--no-figures",
                        "--no-progress"], cwd=work, check=True, stdout=subprocess.DEVNULL)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, nargs="*", default=[1000, 10000])
    parser.add_argument("--replay-steps", type=int, nargs="*", default=[500, 4000])
    parser.add_argument("--keep", type=Path, default=None, metavar="DIR")
    parser.add_argument("--workers", type=int, default=None,
                        help="riskmpc report's --workers (default: its own, the cores)")
    args = parser.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="riskmpc-report-memory-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        for n in args.episodes:
            make_run(work, f"random-{n}", f'episodes = {n}\nagents = ["random"]\n')
            workers = [] if args.workers is None else ["--workers", str(args.workers)]
            mb, tree, seconds, _ = peak_of(["report", f"random-{n}", *workers], work)
            print(f"report, {n:>7} episodes:  peak {mb:7.1f} MB, all processes {tree:7.1f} MB"
                  f"  ({seconds:.1f} s)", flush=True)
        for steps in args.replay_steps:
            make_run(work, f"long-{steps}", f'episodes = 1\nmax_steps = {steps}\n'
                     'agents = ["random"]\n[env]\nparams = [0.2, 0.5]\n')
            mb, tree, seconds, _ = peak_of(["replay", f"long-{steps}", "--agent", "random",
                                            "--episode", "0", "--out", f"long-{steps}.gif"], work)
            print(f"replay, {steps:>7} steps:     peak {mb:7.1f} MB, all processes {tree:7.1f} MB"
                  f"  ({seconds:.1f} s)", flush=True)
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
