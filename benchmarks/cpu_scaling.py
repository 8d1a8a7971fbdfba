"""What two processes get from this machine: the ceiling of any 1 -> 2 worker speed-up.

Times a pure Python loop (``--iterations`` float additions) alone, then as two processes
at once, ``--repeats`` times, and prints each repeat's throughput ratio (two at once
against one alone; 2.00x on two free cores). On a shared or virtual machine two vCPUs
can deliver less: compare a sweep's 1 -> 2 worker scaling (``benchmarks/bench_sweep.py
--workers 1,2``) with this figure from the same hour.

    python benchmarks/cpu_scaling.py
    python benchmarks/cpu_scaling.py --repeats 9 --iterations 40000000
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import time


def work(iterations: int) -> float:
    """Seconds of a loop of ``iterations`` float additions."""
    start = time.perf_counter()
    total = 0.0
    for i in range(iterations):
        total += i * 0.5
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=20_000_000)
    args = parser.parse_args()
    ratios = []
    with multiprocessing.get_context("fork").Pool(2) as pool:
        for repeat in range(args.repeats):
            alone = work(args.iterations)
            start = time.perf_counter()
            pair = pool.map(work, [args.iterations, args.iterations])
            wall = time.perf_counter() - start
            ratios.append(2 * alone / wall)
            print(f"repeat {repeat}: alone {alone:.3f} s; two at once {pair[0]:.3f} and "
                  f"{pair[1]:.3f} s -> {ratios[-1]:.2f}x the throughput", flush=True)
    print(f"median {statistics.median(ratios):.2f}x (range {min(ratios):.2f}-{max(ratios):.2f}x)")


if __name__ == "__main__":
    main()
