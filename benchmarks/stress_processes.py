"""Stress test of the process backend's process management; prints its figures.

    python benchmarks/stress_processes.py                      # 10/5/5/10 trials
    python benchmarks/stress_processes.py --parent-kills 20 --worker-kills 10 \\
        --sigterms 5 --sigints 20 --memory-episodes 10000

Every trial runs ``riskmpc evaluate default --agents random,nominal,risk-averse
--episodes 4 --workers 2`` (a few seconds) in a session of its own, with its stdout and
stderr on pipes (as ``subprocess.run(capture_output=True)`` or ``| cat`` hold them), and
hits it at a random moment:

- ``kill -9`` of the parent (every other trial at any moment, the others once a random
  number of records is stored): how long until the pipes close (every process that held
  them has exited), how many processes of the session are alive 5 s after the kill, and
  whether ``--resume`` completes the folder to exactly the records of an uninterrupted
  run (every field but the wall-clock ones, trajectories included, bit for bit).
- ``kill -9`` of one worker: the run must finish by itself (exit 0) with exactly the
  uninterrupted run's records (the killed episode is rerun in a fresh worker).
- SIGTERM, to the parent (as ``timeout`` sends it) or to the whole group (systemd,
  Slurm): exit 143 within 2 s, one line on stderr, no traceback, no process left.
- SIGINT at any moment from :data:`EARLIEST` on (the fork server's start-up included),
  to the group (Ctrl-C in a terminal) or to the parent (``timeout -s INT``), half of the
  trials followed by a second one 0.1-0.4 s later: exit 130 within 2 s of the first, one
  line, no traceback. A SIGINT that ends the process by the signal itself, silently
  (return code -2, which a shell shows as 130), is counted apart.

- signal pairs (``--signal-pairs N``, default 12): SIGINT then SIGTERM, SIGTERM then
  SIGINT, SIGINT then SIGINT, 0-5 ms apart, at a random moment from :data:`EARLIEST` on,
  to the group and to the parent, on ``evaluate`` (the first six trials) and on ``riskmpc
  sweep default --agents random,nominal --values env.noise_std=0.01,0.02 --episodes 2``
  (the next six): exit 130 or 143 within 2 s of the first, at most one line, no
  traceback, no process left, and ``--resume`` completes the folder to the uninterrupted
  run's records (every cell's, for the sweep).
- ``kill -9`` of a running sweep (``--sweep-kills N``, default 2): its ``command.txt``
  holds the command line, no process is left, and ``--resume`` completes the folder.

``--memory-episodes N`` adds a run of N ``random`` episodes, sampling the parent's VmRSS
from its first stored record to its last. ``--inputs`` and ``--archives`` add the cases
of :mod:`stress_inputs` (every hostile input and OS failure with its exit code and
stderr line; every hostile SB3 archive with its peak RSS). Linux only (``/proc``).
Trials run one at a time; the whole default set takes about 8 minutes on 2 cores. The
issue's figures::

    python benchmarks/stress_processes.py --parent-kills 20 --worker-kills 10 \\
        --sigterms 5 --sigints 20 --memory-episodes 10000 --inputs --archives

Issue 27's (``benchmarks/results/stress-issue27.txt``; the last line counts the input
cases and their failures by kind)::

    python benchmarks/stress_processes.py --parent-kills 4 --worker-kills 2 \\
        --sigterms 2 --sigints 4 --signal-pairs 12 --sweep-kills 2 --inputs --archives
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import stress_inputs

from riskmpc.evaluation.analysis.metrics import METRICS
from riskmpc.evaluation.results.store import ResultsStore
from riskmpc.evaluation.results.trajectory import Trajectory

RUN = ["default", "--agents", "random,nominal,risk-averse", "--episodes", "4", "--workers",
       "2", "--no-figures", "--no-progress"]
#: Seconds allowed from a signal to the exit, and before orphans are counted.
EXIT_WITHIN, ORPHANS_AFTER = 2.0, 5.0
#: The earliest SIGINT, in seconds after the launch: before about 0.1 s it lands in
#: Python's own start-up (site, the import of the package), where Python prints a
#: KeyboardInterrupt traceback or dies by the signal before any riskmpc code runs.
EARLIEST = 0.15


@dataclass
class Tally:
    """Figures of one kind of trial."""

    name: str
    trials: int = 0
    failures: list[str] = field(default_factory=list)
    times: list[float] = field(default_factory=list)
    left: list[int] = field(default_factory=list)
    notes: dict[str, int] = field(default_factory=dict)

    def fail(self, trial: int, why: str) -> None:
        self.failures.append(f"trial {trial}: {why}")

    def note(self, what: str) -> None:
        self.notes[what] = self.notes.get(what, 0) + 1

    def report(self, timed: str) -> str:
        times = (f"{timed}: median {statistics.median(self.times):.2f} s, max "
                 f"{max(self.times):.2f} s; " if self.times else "")
        notes = "".join(f"; {v} {k}" for k, v in sorted(self.notes.items()))
        lines = [f"{self.name}: {self.trials} trials, {self.trials - len(self.failures)} ok; "
                 f"{times}processes left: {sum(self.left)} in all{notes}"]
        return "\n".join(lines + [f"  FAILED {f}" for f in self.failures])


#: The sweep of the signal-pair and sweep-kill trials: 2 cells x 2 agents x 2 episodes.
SWEEP = ["default", "--agents", "random,nominal", "--values", "env.noise_std=0.01,0.02",
         "--episodes", "2", "--reference", "nominal", "--workers", "2", "--no-figures",
         "--no-progress"]
#: The command each kind of trial runs.
COMMANDS = {"evaluate": RUN, "sweep": SWEEP}
#: The signal pairs: a second signal 0-5 ms after the first.
PAIRS = ((signal.SIGINT, signal.SIGTERM), (signal.SIGTERM, signal.SIGINT),
         (signal.SIGINT, signal.SIGINT))


def start(out: Path, *extra: str, command: str = "evaluate") -> subprocess.Popen:
    """``riskmpc evaluate`` of :data:`RUN` (or ``riskmpc sweep`` of :data:`SWEEP`) into
    ``out``, in a new session, on pipes."""
    return subprocess.Popen([sys.executable, "-m", "riskmpc.evaluation.cli", command,
                             *COMMANDS[command], "--out", str(out), *extra],
                            start_new_session=True, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def alive_in_session(sid: int) -> list[int]:
    """Pids of the live (not zombie) processes of session ``sid``."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if os.getsid(int(entry.name)) != sid:
                continue
            stat = (entry / "stat").read_text().rpartition(")")[2].split()
        except (OSError, ProcessLookupError):
            continue
        if stat[0] != "Z":
            pids.append(int(entry.name))
    return pids


def workers_of(parent: int) -> list[int]:
    """The worker processes of a run: the children of its fork server."""
    children: dict[int, list[int]] = {}
    for pid in alive_in_session(parent):
        try:
            ppid = int((Path("/proc") / str(pid) / "stat").read_text().rpartition(")")[2]
                       .split()[1])
        except OSError:
            continue
        children.setdefault(ppid, []).append(pid)
    return [w for server in children.get(parent, []) for w in children.get(server, [])]


def fingerprint(folder: Path) -> dict[tuple[str, int], str]:
    """A digest per (agent, episode) of everything but the wall-clock fields."""
    store = ResultsStore.open(folder)
    out = {}
    for rec in store.records():
        rec = {k: v for k, v in rec.items() if k not in ("wall_time", "traceback")}
        if rec["metrics"]:
            rec["metrics"] = {k: v for k, v in rec["metrics"].items() if not METRICS[k].timing}
        digest = hashlib.sha256(json.dumps(rec, sort_keys=True).encode())
        if rec["status"] == "ok":
            for name, array in sorted(store.trajectory(rec).to_arrays().items()):
                if name not in Trajectory.TIMING:
                    digest.update(name.encode() + np.ascontiguousarray(array).tobytes())
        out[(rec["agent"], rec["episode"])] = digest.hexdigest()
    return out


def finish(proc: subprocess.Popen, since: float, tally: Tally | None = None,
           trial: int = 0) -> tuple[float, str]:
    """Wait until every holder of the run's pipes is gone: (seconds since ``since``,
    stderr). With ``tally``, a wait past :data:`EXIT_WITHIN` is a failure naming the
    processes alive at that moment."""
    try:
        _, err = proc.communicate(timeout=None if tally is None else EXIT_WITHIN)
    except subprocess.TimeoutExpired:
        alive = [f"{pid} {_cmdline(pid)}" for pid in alive_in_session(proc.pid)]
        _, err = proc.communicate(timeout=60)
        tally.fail(trial, f"pipes still open {EXIT_WITHIN} s after the signal, held by "
                          f"{alive} (parent exit code then: {proc.returncode})")
    return time.monotonic() - since, err


def _cmdline(pid: int) -> str:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes()[:80].replace(b"\0", b" ").decode()
    except OSError:
        return "?"


def wait_for_records(out: Path, count: int, proc: subprocess.Popen) -> None:
    """Return once ``out`` holds ``count`` records (or the run has ended)."""
    results = out / "results.jsonl"
    while proc.poll() is None:
        if results.exists() and len(results.read_bytes().splitlines()) >= count:
            return
        time.sleep(0.01)


def folder_fingerprint(folder: Path, command: str) -> dict[tuple, str]:
    """:func:`fingerprint` of a run folder, or of every cell of a sweep folder (keyed by
    cell, agent and episode)."""
    if command == "evaluate":
        return dict(fingerprint(folder))
    return {(cell.name, *key): d for cell in sorted((folder / "cells").iterdir())
            for key, d in fingerprint(cell).items()}


def run_reference(work: Path, command: str = "evaluate") -> tuple[dict[tuple, str], float]:
    out = work / f"reference-{command}"
    t0 = time.monotonic()
    proc = start(out, command=command)
    _, err = proc.communicate()
    if proc.returncode != 0:
        sys.exit(f"the reference {command} failed ({proc.returncode}):\n{err}")
    return folder_fingerprint(out, command), time.monotonic() - t0


def parent_kills(tally: Tally, work: Path, n: int, duration: float,
                 reference: dict[tuple[str, int], str], rng: random.Random) -> None:
    for trial in range(n):
        out = work / f"parent-{trial}"
        proc = start(out)
        if trial % 2:  # at any moment, start-up included
            time.sleep(rng.uniform(0.3, 0.9 * duration))
        else:  # mid-run: once some records are stored
            wait_for_records(out, rng.randrange(len(reference) - 1), proc)
            time.sleep(rng.uniform(0.0, 0.3))
        proc.kill()
        sent = time.monotonic()
        closed, _ = finish(proc, sent)
        tally.times.append(closed)
        time.sleep(max(0.0, ORPHANS_AFTER - (time.monotonic() - sent)))
        left = alive_in_session(proc.pid)
        tally.left.append(len(left))
        tally.trials += 1
        if left:
            tally.fail(trial, f"{len(left)} processes alive 5 s after the kill: {left}")
        if not (out / "config.json").exists():
            tally.note("killed before the folder existed")
            continue
        kept = len((out / "results.jsonl").read_bytes().splitlines())
        tally.note("killed before the first record" if kept == 0 else "killed mid-run"
                   if kept < len(reference) else "killed after the last record")
        resumed = start(out, "--resume")
        _, err = resumed.communicate()
        if resumed.returncode != 0:
            tally.fail(trial, f"--resume exited {resumed.returncode}: {err.strip()[-300:]}")
        elif fingerprint(out) != reference:
            tally.fail(trial, "resumed records differ from the uninterrupted run")
        else:
            tally.note("resumed to the uninterrupted run's records")


def worker_kills(tally: Tally, work: Path, n: int, reference: dict[tuple[str, int], str],
                 rng: random.Random) -> None:
    for trial in range(n):
        out = work / f"worker-{trial}"
        proc = start(out)
        deadline = time.monotonic() + 60
        while not workers_of(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(rng.uniform(0.0, 0.5))  # the workers live for the last seconds only
        victims = workers_of(proc.pid)
        tally.trials += 1
        if not victims:
            tally.fail(trial, "no worker to kill (the run finished first)")
            finish(proc, time.monotonic())
            continue
        os.kill(rng.choice(victims), signal.SIGKILL)
        took, err = finish(proc, time.monotonic())
        tally.times.append(took)
        time.sleep(1.0)
        tally.left.append(len(alive_in_session(proc.pid)))
        if proc.returncode != 0:
            tally.fail(trial, f"exit {proc.returncode}: {err.strip()[-300:]}")
        elif fingerprint(out) != reference:
            tally.fail(trial, "records differ from the uninterrupted run")
        if tally.left[-1]:
            tally.fail(trial, f"{tally.left[-1]} processes left")


def send_again(send, pid: int, signum: int) -> None:
    """``send(pid, signum)`` unless the process (or group) is gone."""
    try:
        send(pid, signum)
    except ProcessLookupError:
        pass


def settle(tally: Tally, proc: subprocess.Popen, sent: float, trial: int
           ) -> tuple[str, list[int]]:
    """A signalled trial's end: (stderr, processes of its session alive 1 s later)."""
    took, err = finish(proc, sent, tally, trial)
    tally.times.append(took)
    time.sleep(1.0)
    left = alive_in_session(proc.pid)
    tally.left.append(len(left))
    tally.trials += 1
    return err, left


def signals(tally: Tally, work: Path, n: int, signum: int, duration: float, earliest: float,
            rng: random.Random) -> None:
    code = 128 + signum
    for trial in range(n):
        proc = start(work / f"{signal.Signals(signum).name}-{trial}")
        group = trial % 2 == 0
        time.sleep(rng.uniform(earliest, 0.9 * duration))
        sent = time.monotonic()
        (os.killpg if group else os.kill)(proc.pid, signum)
        if signum == signal.SIGINT and trial % 4 in (1, 2):  # a second Ctrl-C
            time.sleep(rng.uniform(0.1, 0.4))
            send_again(os.killpg if group else os.kill, proc.pid, signum)
            tally.note("with a second SIGINT")
        err, left = settle(tally, proc, sent, trial)
        lines = err.strip().splitlines()
        if proc.returncode == 0:
            tally.note("finished before the signal")
        elif proc.returncode == -signum and not err.strip():
            tally.note("ended by the signal itself (before Python's handlers)")
        elif proc.returncode != code:
            tally.fail(trial, f"exit {proc.returncode}: {err.strip()[-300:]}")
        elif len(lines) != 1 or "Traceback" in err:
            tally.fail(trial, f"{len(lines)} lines on stderr: {err.strip()[-300:]}")
        if left:
            tally.fail(trial, f"{len(left)} processes left: {left}")
        tally.note("to the process group" if group else "to the parent only")


def resumed_to(tally: Tally, trial: int, out: Path, command: str,
               reference: dict) -> None:
    """``--resume`` of an interrupted folder must complete it to ``reference``'s records."""
    if not (out / ("config.json" if command == "evaluate" else "sweep.json")).exists():
        tally.note("stopped before the folder existed")
        return
    resumed = start(out, "--resume", command=command)
    _, err = resumed.communicate()
    if resumed.returncode != 0:
        tally.fail(trial, f"--resume exited {resumed.returncode}: {err.strip()[-300:]}")
    elif folder_fingerprint(out, command) != reference:
        tally.fail(trial, "resumed records differ from the uninterrupted run (data lost)")
    else:
        tally.note("resumed to the uninterrupted run's records")


def signal_pairs(tally: Tally, work: Path, n: int, durations: dict[str, float],
                 references: dict[str, dict], rng: random.Random) -> None:
    """Two signals 0-5 ms apart (:data:`PAIRS`) at a random moment, to the parent or the
    group, on ``evaluate`` and on ``sweep``: exit 130 or 143 within :data:`EXIT_WITHIN`
    of the first, at most one line, no traceback, no process left; then ``--resume``."""
    for trial in range(n):
        first, second = PAIRS[trial % len(PAIRS)]
        group = (trial // len(PAIRS)) % 2 == 0
        command = ("evaluate", "sweep")[(trial // (2 * len(PAIRS))) % 2]
        out = work / f"pair-{trial}"
        proc = start(out, command=command)
        time.sleep(rng.uniform(EARLIEST, 0.9 * durations[command]))
        send = os.killpg if group else os.kill
        sent = time.monotonic()
        send(proc.pid, first)
        time.sleep(rng.uniform(0.0, 0.005))
        send_again(send, proc.pid, second)
        err, left = settle(tally, proc, sent, trial)
        tally.note(f"{first.name}+{second.name} to the {'group' if group else 'parent'}, "
                   f"{command}")
        lines = err.strip().splitlines()
        if proc.returncode == 0:
            tally.note("finished before the signals")
        elif proc.returncode in (-first, -second) and not err.strip():
            tally.note("ended by the signal itself (before Python's handlers)")
        elif proc.returncode not in (130, 143):
            tally.fail(trial, f"{command}, {first.name}+{second.name}: exit "
                              f"{proc.returncode}: {err.strip()[-300:]}")
        if len(lines) > 1 or "Traceback" in err:
            tally.fail(trial, f"{command}, {first.name}+{second.name}: {len(lines)} lines on "
                              f"stderr: {err.strip()[-300:]}")
        if left:
            tally.fail(trial, f"{len(left)} processes left: {left}")
        resumed_to(tally, trial, out, command, references[command])


def sweep_kills(tally: Tally, work: Path, n: int, duration: float, reference: dict,
                rng: random.Random) -> None:
    """``kill -9`` of a running sweep: its ``command.txt`` holds the command; ``--resume``
    completes the folder."""
    for trial in range(n):
        out = work / f"sweep-kill-{trial}"
        proc = start(out, command="sweep")
        while proc.poll() is None and not (out / "command.txt").exists():
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.8 * duration))
        proc.kill()
        sent = time.monotonic()
        closed, _ = finish(proc, sent)
        tally.times.append(closed)
        time.sleep(1.0)
        tally.left.append(len(alive_in_session(proc.pid)))
        tally.trials += 1
        want = " ".join(["riskmpc sweep", *SWEEP, "--out", str(out)])
        text = (out / "command.txt").read_text() if (out / "command.txt").exists() else ""
        if text.splitlines()[:1] != [want]:
            tally.fail(trial, f"command.txt holds {text[:300]!r}, not {want!r}")
        else:
            tally.note("command.txt held the command")
        if tally.left[-1]:
            tally.fail(trial, f"{tally.left[-1]} processes left")
        resumed_to(tally, trial, out, "sweep", reference)


def memory(work: Path, episodes: int) -> str:
    out = work / "memory"
    proc = subprocess.Popen([sys.executable, "-m", "riskmpc.evaluation.cli", "evaluate",
                             "default", "--agents", "random", "--episodes", str(episodes),
                             "--no-figures", "--no-progress", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    results = out / "results.jsonl"
    samples: list[tuple[int, int]] = []  # (records stored, VmRSS kB)
    while proc.poll() is None:
        try:
            stored = len(results.read_bytes().splitlines()) if results.exists() else 0
            status = (Path("/proc") / str(proc.pid) / "status").read_text()
        except OSError:
            break
        if "VmRSS:" not in status:  # exiting: a zombie has no memory left to show
            break
        rss = int(status.split("VmRSS:")[1].split()[0])
        if 0 < stored < episodes:
            samples.append((stored, rss))
        time.sleep(0.5)
    proc.wait()
    if proc.returncode != 0 or len(samples) < 2:
        return f"memory: the run failed or was too short ({proc.returncode})"
    (n0, r0), (n1, r1) = samples[0], samples[-1]
    return (f"memory: {episodes} random episodes, parent VmRSS {r0 / 1024:.1f} MB at record "
            f"{n0} -> {r1 / 1024:.1f} MB at record {n1}: +{(r1 - r0) / 1024:.1f} MB, "
            f"{(r1 - r0) * 1024 / max(1, n1 - n0):.0f} bytes per episode "
            f"(peak {max(r for _, r in samples) / 1024:.1f} MB)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--parent-kills", type=int, default=10)
    parser.add_argument("--worker-kills", type=int, default=5)
    parser.add_argument("--sigterms", type=int, default=5)
    parser.add_argument("--sigints", type=int, default=10)
    parser.add_argument("--signal-pairs", type=int, default=12,
                        help="trials of two signals 0-5 ms apart (evaluate, then sweep)")
    parser.add_argument("--sweep-kills", type=int, default=2)
    parser.add_argument("--memory-episodes", type=int, default=0)
    parser.add_argument("--inputs", action="store_true",
                        help="also every hostile input and OS failure (stress_inputs.py)")
    parser.add_argument("--archives", action="store_true",
                        help="also every hostile SB3 archive, with its peak RSS")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random moments")
    parser.add_argument("--keep", action="store_true", help="keep the run folders")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    work = Path(tempfile.mkdtemp(prefix="riskmpc-stress-"))
    try:
        reference, duration = run_reference(work)
        print(f"reference run: {len(reference)} records in {duration:.1f} s "
              f"({' '.join(RUN)})", flush=True)
        parent = Tally("kill -9 of the parent")
        parent_kills(parent, work, args.parent_kills, duration, reference, rng)
        print(parent.report("pipes closed after the kill"), flush=True)
        worker = Tally("kill -9 of one worker")
        worker_kills(worker, work, args.worker_kills, reference, rng)
        print(worker.report("run finished after the kill"), flush=True)
        term = Tally("SIGTERM")
        signals(term, work, args.sigterms, signal.SIGTERM, duration, 0.3, rng)
        print(term.report("exit after the signal"), flush=True)
        sigint = Tally("SIGINT")
        signals(sigint, work, args.sigints, signal.SIGINT, duration, EARLIEST, rng)
        print(sigint.report("exit after the (first) signal"), flush=True)
        if args.signal_pairs or args.sweep_kills:
            sweep_reference, sweep_duration = run_reference(work, "sweep")
            print(f"reference sweep: {len(sweep_reference)} records in {sweep_duration:.1f} s "
                  f"({' '.join(SWEEP)})", flush=True)
            pairs = Tally("signal pairs")
            signal_pairs(pairs, work, args.signal_pairs,
                         {"evaluate": duration, "sweep": sweep_duration},
                         {"evaluate": reference, "sweep": sweep_reference}, rng)
            print(pairs.report("exit after the first signal"), flush=True)
            sweep_kill = Tally("kill -9 of a sweep")
            sweep_kills(sweep_kill, work, args.sweep_kills, sweep_duration, sweep_reference,
                        rng)
            print(sweep_kill.report("pipes closed after the kill"), flush=True)
        if args.memory_episodes:
            print(memory(work, args.memory_episodes), flush=True)
        failed = ((stress_inputs.input_cases(work / "inputs") if args.inputs else [])
                  + (stress_inputs.archive_cases(work) if args.archives else []))
        if args.inputs or args.archives:
            print(f"inputs/archives: {len(failed)} case(s) failed {failed}", flush=True)
            print(f"inputs: {stress_inputs.summary(failed)}", flush=True)
    finally:
        if args.keep:
            print(f"run folders kept in {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
