"""Hostile and clumsy inputs, OS failures and hostile archives: exit code and stderr of each.

Run through ``benchmarks/stress_processes.py --inputs --archives`` (or alone:
``python benchmarks/stress_inputs.py``; only the issue-27 cases:
``python benchmarks/stress_inputs.py --issue27``). Every case runs ``riskmpc`` in a
subprocess (a session of its own, killed as a hang after its timeout), as a user would, and
prints one :data:`LINE`: its exit code against the documented one (``docs/cli.md``), its
error lines and whether stderr holds a traceback; a further check that fails prints
``FAILED`` under it. A failure names its kind: hang, traceback, exit, error lines, check or
data lost. The cases:

- damaged and hostile folders (issue 26): ``--out`` a file, a non-UTF-8 preset, values and
  sizes out of bounds, an unreachable ``--scheduler``, ``--resume`` with and against the
  stored options, a damaged ``config.json``, bad ``results.jsonl`` lines, a damaged or
  missing trajectory, a linked ``results.jsonl``, another riskmpc version;
- issue 27 (:func:`issue27_cases`): a sweep of 10^6 cells and an axis of 10^8 values
  refused before planning (and how fast); an agent asleep in ``act`` with
  ``--episode-timeout 2`` on the serial, process and Dask backends; ``horizon x
  n_scenarios`` at their maxima; each command on the other's folder; a second writer of a
  run and of a sweep (refused naming the first's pid; the first completes its folder);
  trajectories with wrong keys, a wrong dtype, a wrong shape and a 1 MB member inflating
  to 1.1 GB (``report`` names each once and writes the report, ``replay`` refuses each);
  nesting 5000 deep in a preset (arrays and tables), a ``--set`` and a ``--values`` value,
  ``config.json`` and a ``results.jsonl`` line; ``--values`` with a TOML table after the
  value; a 100 MB bad value in a preset and in a ``results.jsonl`` line (stderr and
  ``report.md`` sizes); ``os:system``, a function and a class without the agent protocol
  as preset agents, ``--set agents`` and a variant's ``agent`` (nothing called: no marker
  file); plug-ins that ``os._exit`` or raise ``KeyboardInterrupt`` at import, when built
  or in ``act`` (``riskmpc agents``, ``--agents zero,X`` on the serial and process
  backends, ``agents = "all"``); a ``module:Class`` agent edited between a run (and a
  sweep) and its ``--resume`` (and ``--force``); ``env.params``, ``noise_std``, the prior
  bounds from 1e-300 and ``force_limit`` 1e300; a SAC policy file of NaN weights and one
  that does not exist; ``env.reset`` options of the wrong type (Python, ``python -c``);
- OS failures: the full-disk and read-only cases mount a small tmpfs (root only; skipped
  otherwise), the lost-scheduler case starts ``dask scheduler`` and ``dask worker`` and
  kills the scheduler with SIGKILL mid-run;
- each archive of :mod:`riskmpc.agents.rl.archive_bombs` (at the issue's sizes, 1 GiB) is
  read in a fresh process whose peak RSS is reported.

The signals (pairs of them, ``kill -9`` of a sweep) are ``stress_processes.py``'s.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from riskmpc.agents.rl import archive_bombs

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout: its tests
from tests.helpers import HOSTILE_MODULES, HOSTILE_PLUGINS, install_distribution, npy_bytes  # noqa: E402

TINY = 'episodes = 3\nmax_steps = 5\nagents = ["random"]\n'
LINE = "{case:44s} exit {code:>3} (want {want:>3}), {lines} line(s){tb}: {last}"


#: Exit code shown for a case that did not end within its timeout (a hang).
HANG = -999


def riskmpc(*args: str, cwd: Path, timeout: float = 300,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``riskmpc ARGS`` in ``cwd`` on pipes (a session of its own); one still running after
    ``timeout`` s is killed with its group and returned with exit code :data:`HANG`."""
    return command([sys.executable, "-m", "riskmpc.evaluation.cli", *args], cwd, timeout, env)


def command(argv: list[str], cwd: Path, timeout: float = 300,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """Run ``argv`` as :func:`riskmpc` does."""
    proc = subprocess.Popen(argv, cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        return subprocess.CompletedProcess(argv, HANG, out, err + f"\nHANG: {timeout} s")
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


#: How many cases :func:`report_case` has printed.
COUNTED = {"cases": 0}


def summary(failures: list[str]) -> str:
    """The cases run and the failures by kind."""
    kinds = {kind: sum(f"({kind}" in f for f in failures) for kind in
             ("traceback", "hang", "exit", "data lost", "check", "error lines")}
    return (f"{COUNTED['cases']} case(s): {kinds['traceback']} traceback(s), {kinds['hang']} "
            f"hang(s), {kinds['exit']} wrong exit code(s), {kinds['data lost']} with data "
            f"lost, {kinds['error lines']} with more error lines, {kinds['check']} other "
            "failed check(s)")


def report_case(case: str, res: subprocess.CompletedProcess, want: int,
                failures: list[str]) -> None:
    """Print one case's line; a wrong code, a traceback, a hang or more than one error line
    fails (the failure names its kind)."""
    COUNTED["cases"] += 1
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.startswith("riskmpc")]
    tb = ", TRACEBACK" if "Traceback" in res.stderr else ""
    print(LINE.format(case=case, code=res.returncode, want=want, lines=len(lines), tb=tb,
                      last=(lines or res.stderr.strip().splitlines() or [""])[-1][:150]),
          flush=True)
    if res.returncode == HANG:
        failures.append(f"{case} (hang)")
    elif tb:
        failures.append(f"{case} (traceback)")
    elif res.returncode != want:
        failures.append(f"{case} (exit {res.returncode}, want {want})")
    elif len(lines) > (1 if want else 0):
        failures.append(f"{case} ({len(lines)} error lines)")


def _run(work: Path, name: str, *extra: str) -> Path:
    out = work / name
    res = riskmpc("evaluate", "tiny.toml", "--backend", "serial", "--no-progress",
                  "--no-figures", "--out", str(out), *extra, cwd=work)
    if res.returncode != 0:
        raise SystemExit(f"setup run {name} failed: {res.stderr}")
    return out


def _edit_line(out: Path, line: bytes | None, replace_first: bool = False) -> None:
    path = out / "results.jsonl"
    lines = path.read_bytes().splitlines(keepends=True)
    if replace_first:
        lines[0] = line
    else:
        lines.append(line)
    path.write_bytes(b"".join(lines))


def input_cases(work: Path) -> list[str]:
    """Every case of the issue's items 5, 7, 8, 9 and 10; returns the failed ones."""
    failures: list[str] = []
    work.mkdir(parents=True, exist_ok=True)
    (work / "tiny.toml").write_text(TINY)
    (work / "afile").write_text("")
    (work / "latin1.toml").write_bytes("description = 'caf\xe9'\n".encode("latin-1"))
    bad = {"noise0": "[env]\nnoise_std = 0\n", "huge": "[env]\nparams = [1e300, 0.5]\n"}
    for name, body in bad.items():
        (work / f"{name}.toml").write_text(TINY + body)
    (work / "particles.toml").write_text(TINY.replace('["random"]', '["nominal"]')
                                         + "[agent.nominal]\nn_particles = 200000000\n")

    def case(name: str, want: int, *args: str) -> subprocess.CompletedProcess:
        res = riskmpc(*args, cwd=work)
        report_case(name, res, want, failures)
        return res

    ev = ("evaluate", "--backend", "serial", "--no-progress", "--no-figures")
    case("--out naming a file", 2, *ev, "tiny.toml", "--out", "afile")
    case("non-UTF-8 preset", 2, *ev, "latin1.toml")
    case("noise_std = 0", 2, *ev, "noise0.toml")
    case("params = [1e300, 0.5]", 2, *ev, "huge.toml")
    case("n_particles = 200000000", 2, *ev, "particles.toml")
    case("--episodes 1000000000", 2, *ev, "tiny.toml", "--episodes", "1000000000")
    case("--scheduler inproc://x", 2, *ev[:1], "tiny.toml", "--backend", "dask",
         "--scheduler", "inproc://x", "--out", "dask-bad")
    t0 = time.monotonic()
    case("--scheduler with nothing there (2 s timeout)", 2, *ev[:1], "tiny.toml", "--backend",
         "dask", "--scheduler", f"tcp://127.0.0.1:{_free_port()}", "--connect-timeout", "2",
         "--out", "dask-none")
    print(f"{'':44s} took {time.monotonic() - t0:.1f} s; folders left: "
          f"{[p.name for p in work.glob('dask-*')]}")
    out = _run(work, "plain")
    case("--resume with no other option", 0, *ev[:1], "--out", str(out), "--resume",
         "--no-progress", "--no-figures")
    case("--resume --episodes 5 (extend)", 0, *ev[:1], "--out", str(out), "--resume",
         "--episodes", "5", "--no-progress", "--no-figures")
    case("--resume --seed 7 (contradicts)", 2, *ev[:1], "--out", str(out), "--resume",
         "--seed", "7")
    case("--resume --episodes 2 (shortens)", 2, *ev[:1], "--out", str(out), "--resume",
         "--episodes", "2")
    out = _run(work, "config")
    (out / "config.json").write_text('{"episodes": 3,')
    case("damaged config.json: --resume", 2, *ev[:1], "--out", str(out), "--resume")
    case("damaged config.json: report", 2, "report", str(out), "--no-figures")
    for label, line in (("{}", b"{}\n"), ("null", b"null\n"),
                        ('"episode": "5"', None), ("NUL line", b"\0" * 40 + b"\n"),
                        ("foreign record", None)):
        out = _run(work, f"line-{len(failures)}-{abs(hash(label))}")
        if line is None:
            rec = json.loads((out / "results.jsonl").read_bytes().splitlines()[0])
            if label == "foreign record":
                rec["seeds"]["env"] += 1
            else:
                rec["episode"] = "5"
            line = (json.dumps(rec) + "\n").encode()
        _edit_line(out, line)
        case(f"results.jsonl line {label}: report", 0, "report", str(out), "--no-figures")
        case(f"results.jsonl line {label}: --resume", 2, *ev[:1], "--out", str(out),
             "--resume")
    out = _run(work, "traj")
    first = json.loads((out / "results.jsonl").read_bytes().splitlines()[0])
    (out / first["trajectory"]).write_bytes(b"PK\x03\x04 damaged")
    (out / json.loads((out / "results.jsonl").read_bytes().splitlines()[1])["trajectory"]
     ).unlink()
    case("damaged + missing trajectory: report", 0, "report", str(out))
    res = case("damaged + missing trajectory: --resume", 0, *ev[:1], "--out", str(out),
               "--resume", "--no-progress", "--no-figures")
    print(f"{'':44s} {res.stdout.strip().splitlines()[-1]}")
    out = _run(work, "link")
    target = work / "elsewhere.jsonl"
    shutil.move(out / "results.jsonl", target)
    (out / "results.jsonl").symlink_to(target)
    before = target.read_bytes()
    case("symlinked results.jsonl: --resume", 2, *ev[:1], "--out", str(out), "--resume")
    print(f"{'':44s} link target unchanged: {target.read_bytes() == before}")
    out = _run(work, "version")
    sessions = json.loads((out / "provenance.json").read_text())
    sessions["sessions"][-1]["versions"]["riskmpc"] = "0.0.1"
    (out / "provenance.json").write_text(json.dumps(sessions))
    case("--resume, another riskmpc version", 2, *ev[:1], "--out", str(out), "--resume")
    case("--resume --force, another version", 0, *ev[:1], "--out", str(out), "--resume",
         "--force", "--no-progress", "--no-figures")
    failures += issue27_cases(work / "issue27")
    failures += _tmpfs_cases(work, case)
    failures += _lost_scheduler(work)
    return failures


# --- issue 27: every outcome of the issue, as a user hits it through the command line -------
#: a module the cases import by ``module:attr``: a hanging agent, a slow one, a function
#: and a class without the agent protocol that would leave a marker file if ever called
HOSTILE_MODULE = '''
import time
from pathlib import Path

from riskmpc.agents.base import BaseAgent

MARKER = Path(__file__).with_name("called.marker")


def touch(*args, **kwargs):
    MARKER.write_text("called")


class Touchy:
    def __init__(self, *args, **kwargs):
        MARKER.write_text("built")


class Sleeper(BaseAgent):
    name = "sleeper"

    def _reset(self, observation, seed):
        pass

    def _act(self, observation):
        while True:
            time.sleep(3600)


class Slow(BaseAgent):
    name = "slow"

    def _reset(self, observation, seed):
        pass

    def _act(self, observation):
        time.sleep(0.05)
        return 0.0
'''
#: a plug-in module's source: ``ZeroForce``, pushing with FORCE N (edited between runs)
EDITABLE = '''
from riskmpc.agents.base import BaseAgent

FORCE = {force}


class Agent(BaseAgent):
    name = "editable"

    def _reset(self, observation, seed):
        pass

    def _act(self, observation):
        return FORCE
'''
#: hostile plug-ins (``tests/helpers.py``) and the agent that pushes with 0 N beside them
PLUGINS = HOSTILE_PLUGINS
PLUGIN_MODULES = {**HOSTILE_MODULES, "p_zero": EDITABLE.format(force=0.0)}
#: why each hostile plug-in's episodes fail
PLUGIN_REASONS = {
    "exit-import": "the process ended (exit code 7) while importing p_exit_import:A",
    "kbd-import": "KeyboardInterrupt", "exit-build":
    "the process ended (exit code 5) while building agent 'exit-build'",
    "kbd-act": "KeyboardInterrupt"}
DEEP = "[" * 5000 + "]" * 5000


class Cases:
    """Runs ``riskmpc`` cases in ``work`` (with ``PYTHONPATH`` = ``path``), prints each one's
    :data:`LINE` and collects the failures, each naming its kind."""

    def __init__(self, work: Path, failures: list[str], *path: Path) -> None:
        self.work, self.failures = work, failures
        self.env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [*map(str, path), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        self.seconds = 0.0

    def __call__(self, name: str, want: int, *args: str, says: tuple[str, ...] = (),
                 timeout: float = 300) -> subprocess.CompletedProcess:
        """Case ``name``: exit code ``want``, and its stderr says each of ``says``."""
        t0 = time.monotonic()
        res = riskmpc(*args, cwd=self.work, timeout=timeout, env=self.env)
        self.seconds = time.monotonic() - t0
        report_case(name, res, want, self.failures)
        missing = [s for s in says if s not in res.stderr]
        self.expect(name, not missing, f"stderr lacks {missing}")
        return res

    def expect(self, name: str, ok: bool, why: str, kind: str = "check") -> None:
        """A further check of case ``name``: ``kind`` is "check" or "data lost"."""
        if not ok:
            print(f"{'':44s} FAILED: {why}", flush=True)
            self.failures.append(f"{name} ({kind}: {why[:200]})")

    def note(self, text: str) -> None:
        print(f"{'':44s} {text}", flush=True)

    def records(self, folder: str) -> dict[tuple[str, int], dict]:
        path = self.work / folder / "results.jsonl"
        lines = path.read_text().splitlines() if path.exists() else []
        return {(r["agent"], r["episode"]): r for r in map(json.loads, lines)}


def issue27_cases(work: Path) -> list[str]:
    """Every outcome of issue 27 (items 1-7 but the signals, in ``stress_processes``)."""
    failures: list[str] = []
    work.mkdir(parents=True, exist_ok=True)
    (work / "tiny.toml").write_text(TINY)
    (work / "hostile.py").write_text(HOSTILE_MODULE)
    c = Cases(work, failures, work)
    _bounds(c)
    _foreign_folders(c)
    _files(c)
    _deep_and_long(c)
    _only_agents(c)
    _plugins(c)
    _code_changes(c)
    _values(c)
    return failures


def _bounds(c: Cases) -> None:
    """Item 1: sweep sizes, a hanging agent on every backend, one step's budget."""
    for name, grid in (("sweep of 10^6 cells", ["--grid", "env.params.m=0.1:0.4:1000",
                                                 "--grid", "env.params.l=0.3:0.9:1000"]),
                       ("sweep axis of 10^8 values", ["--grid",
                                                      "env.params.m=0.1:0.4:100000000"])):
        c(name, 2, "sweep", "tiny.toml", *grid, "--out", "s-big",
          says=("1000000 cells" if "cells" in name else "100000000 values",))
        c.expect(name, c.seconds < 30 and not (c.work / "s-big").exists(),
                 f"took {c.seconds:.1f} s or made its folder")
        c.note(f"refused in {c.seconds:.1f} s (the command's start-up included)")
    import importlib.util

    backends = ["serial", "process"] + (["dask"] if importlib.util.find_spec("distributed")
                                        else [])
    for backend in backends:
        name = f"agent asleep in act, timeout 2 s: {backend}"
        out = f"sleeper-{backend}"
        res = c(name, 1, "evaluate", "tiny.toml", "--agents", "hostile:Sleeper,random",
                "--backend", backend, "--workers", "2", "--episode-timeout", "2",
                "--no-progress", "--no-figures", "--out", out, timeout=240)
        recs = c.records(out)
        timed = [r for r in recs.values() if r["agent"] == "hostile:Sleeper"
                 and str(r.get("error", "")).startswith("timed out after 2 s")]
        ok = [r for r in recs.values() if r["agent"] == "random" and r["status"] == "ok"]
        c.expect(name, len(timed) == 3 and len(ok) == 3 and "interrupted" not in res.stderr,
                 f"{len(timed)} timed out, {len(ok)} random ok of 3 each", "data lost")
        c.note(f"{len(timed)} sleeper episodes timed out, {len(ok)} random ok, "
               f"{c.seconds:.1f} s")
    (c.work / "budget.toml").write_text(TINY.replace('["random"]', '["risk-averse"]') +
                                        "[agent.risk-averse]\nhorizon = 1000\n"
                                        "n_scenarios = 10000\n")
    c("horizon 1000 x n_scenarios 10000", 2, "evaluate", "budget.toml", "--out", "budget",
      says=("horizon 1000 x n_scenarios 10000 = 1e+07 per step",))


def _run_in(c: Cases, out: str, *args: str) -> None:
    res = riskmpc("evaluate", "tiny.toml", "--backend", "serial", "--no-progress",
                  "--no-figures", "--out", out, *args, cwd=c.work, env=c.env)
    if res.returncode != 0:
        raise SystemExit(f"setup run {out} failed: {res.stderr}")


SWEEP = ("sweep", "tiny.toml", "--values", "env.noise_std=0.01,0.02", "--episodes", "1",
         "--reference", "random", "--backend", "serial", "--no-progress", "--no-figures")


def _foreign_folders(c: Cases) -> None:
    """Item 2: each command refuses the other's folder; a second writer is refused."""
    _run_in(c, "a-run")
    c("sweep setup", 0, *SWEEP, "--out", "a-sweep")
    c("sweep --out an evaluate folder", 2, *SWEEP, "--out", "a-run",
      says=("is a run folder made by `riskmpc evaluate`",))
    c("evaluate --out a sweep folder", 2, "evaluate", "tiny.toml", "--out", "a-sweep",
      says=("is a sweep folder made by `riskmpc sweep`",))
    c("evaluate --resume a sweep folder", 2, "evaluate", "--out", "a-sweep", "--resume",
      says=("is a sweep folder",))
    (c.work / "slow.toml").write_text('episodes = 4\nmax_steps = 80\n'
                                      'agents = ["hostile:Slow"]\n')
    slow_sweep = ("sweep", "slow.toml", "--values", "env.noise_std=0.01,0.02", "--reference",
                  "hostile:Slow", "--backend", "serial", "--no-progress", "--no-figures")
    for command, args, results in (
            ("evaluate", ("evaluate", "slow.toml", "--backend", "serial", "--no-progress",
                          "--no-figures"), "two-evaluate/results.jsonl"),
            ("sweep", slow_sweep, "two-sweep/cells/000_noise_std=0.01/results.jsonl")):
        _second_writer(c, command, args, f"two-{command}", c.work / results)


def _second_writer(c: Cases, command: str, args: tuple[str, ...], out: str,
                   results: Path) -> None:
    """A second writer of a folder being written (by ``args``) is refused naming the first;
    the first completes its folder."""
    first = subprocess.Popen([sys.executable, "-m", "riskmpc.evaluation.cli", *args,
                              "--out", out], cwd=c.work, env=c.env, stdin=subprocess.DEVNULL,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    while first.poll() is None and not (results.exists() and results.read_bytes()):
        time.sleep(0.05)
    name = f"second writer: {command} --resume"
    c(name, 2, *args, "--out", out, "--resume", says=(f"pid {first.pid}",))
    c(f"second writer: {command} --resume --force", 2, *args, "--out", out, "--resume",
      "--force", says=(f"pid {first.pid}",))
    c.expect(name, first.poll() is None, "the first had ended before the second writers came")
    _, err = first.communicate(timeout=300)
    cells = [results.parent] if command == "evaluate" else sorted(
        (c.work / out / "cells").iterdir())
    recs = [r for cell in cells for r in c.records(str(cell.relative_to(c.work))).values()]
    c.expect(name, first.returncode == 0 and len(recs) == 4 * len(cells) and all(
        r["status"] == "ok" for r in recs),
        f"first run: exit {first.returncode}, {len(recs)} records: {err[-200:]}", "data lost")
    c.note(f"the first {command}: exit {first.returncode}, {len(recs)} of {4 * len(cells)} "
           "records, all ok")


def _rewrite_npz(path: Path, change: Callable[[dict[str, bytes]], dict[str, bytes]],
                 bomb: str | None = None) -> None:
    """Rewrite ``path`` with ``change`` applied to its members; with ``bomb``, that member
    is its header followed by 1.1 GB of zeros (about 1 MB deflated)."""
    import zipfile

    with zipfile.ZipFile(path) as archive:
        members = change({n: archive.read(n) for n in archive.namelist()})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            if name != bomb:
                archive.writestr(name, data)
                continue
            with archive.open(name, "w", force_zip64=True) as member:
                member.write(data)
                chunk = bytes(2**24)
                for _ in range(66):
                    member.write(chunk)


def _files(c: Cases) -> None:
    """Item 3: malformed trajectories in a finished run: report goes on, replay refuses."""
    import numpy as np

    (c.work / "five.toml").write_text(TINY.replace("episodes = 3", "episodes = 5"))
    res = riskmpc("evaluate", "five.toml", "--backend", "serial", "--no-progress",
                  "--no-figures", "--out", "npz", cwd=c.work, env=c.env)
    assert res.returncode == 0, res.stderr
    recs = c.records("npz")
    bad = {"wrong keys": lambda m: {("foo.npy" if k == "actions.npy" else k): v
                                    for k, v in m.items()},
           "wrong dtype": lambda m: {**m, "stage_costs.npy": npy_bytes(np.zeros(5, dtype=np.int64))},
           "wrong shape": lambda m: {**m, "actions.npy": npy_bytes(np.zeros((2, 3)))},
           "bomb past 1 GB": lambda m: m}
    files = {}
    for episode, (kind, change) in enumerate(bad.items(), start=1):
        path = c.work / "npz" / recs["random", episode]["trajectory"]
        _rewrite_npz(path, change, bomb="radius.npy" if kind.startswith("bomb") else None)
        files[kind] = (episode, path)
        c.note(f"{kind}: {path.name}, {path.stat().st_size} bytes")
    res = c("4 malformed trajectories: report", 0, "report", "npz")
    for kind, (_, path) in files.items():
        naming = [ln for ln in res.stderr.splitlines() if path.name in ln]
        c.expect(f"report: {kind}", len(naming) == 1, f"{len(naming)} stderr lines name it")
    report = c.work / "npz" / "report.md"
    c.expect("report", report.exists() and all(p.name in report.read_text()
                                               for _, p in files.values()),
             "report.md missing or not naming every file")
    c.note(f"report.md {report.stat().st_size if report.exists() else 0} bytes, "
           f"{c.seconds:.1f} s")
    for kind, (episode, path) in files.items():
        c(f"replay of a trajectory with {kind}", 2, "replay", "npz", "--agent", "random",
          "--episode", str(episode), "--out", "x.gif", says=(path.name,))


def _deep_and_long(c: Cases) -> None:
    """Item 3: nesting past 32 levels anywhere, text after a value, a 100 MB bad value."""
    (c.work / "deep.toml").write_text(TINY + f"x = {DEEP}\n")
    (c.work / "deep-tables.toml").write_text(TINY + "[" + ".".join(["a"] * 5000) + "]\n")
    ev = ("evaluate", "--backend", "serial", "--no-progress", "--no-figures")
    nested = ("nested deeper than 32 levels",)
    for name, args in (("preset nested 5000 deep", ("deep.toml",)),
                       ("preset tables nested 5000 deep", ("deep-tables.toml",)),
                       ("--set value nested 5000 deep", ("tiny.toml", "--set",
                                                         f"env.params={DEEP}"))):
        res = c(name, 2, *ev, *args, "--out", "deep", says=nested)
        c.expect(name, "RecursionError" not in res.stderr, "RecursionError")
    c("--values value nested 5000 deep", 2, *SWEEP[:2], "--values", f"env.params={DEEP}",
      "--reference", "random", "--out", "deep-s", says=nested)
    c("--values with a TOML table after the value", 2, *SWEEP[:2], "--values",
      "env.noise_std=0.01,0.02\n[env]\nx = 1", "--reference", "random", "--out", "deep-s",
      says=("a value is one line",))
    _run_in(c, "deep-config")
    (c.work / "deep-config" / "config.json").write_text(DEEP)
    c("config.json nested 5000 deep: report", 2, "report", "deep-config", says=nested)
    c("config.json nested 5000 deep: --resume", 2, "evaluate", "--out", "deep-config",
      "--resume", says=nested)
    _run_in(c, "deep-line")
    with open(c.work / "deep-line" / "results.jsonl", "a") as results:
        results.write(DEEP + "\n")
    c("results.jsonl line nested 5000 deep: report", 0, "report", "deep-line",
      "--no-figures", says=nested)
    c("results.jsonl line nested 5000 deep: --resume", 2, "evaluate", "--out", "deep-line",
      "--resume", says=nested)
    huge = "a" * 100_000_000
    (c.work / "huge.toml").write_text(TINY.replace('["random"]', '["risk-averse"]')
                                      + f'[agent.risk-averse]\nregion = "{huge}"\n')
    res = c("a 100 MB bad value in a preset", 2, *ev, "huge.toml", "--out", "huge",
            says=("characters cut",))
    c.expect("a 100 MB bad value", len(res.stderr) < 3000, f"stderr {len(res.stderr)} chars")
    c.note(f"stderr {len(res.stderr)} characters, {c.seconds:.1f} s")
    _run_in(c, "huge-line")
    rec = json.loads((c.work / "huge-line" / "results.jsonl").read_text().splitlines()[0])
    rec["agent"] = huge
    with open(c.work / "huge-line" / "results.jsonl", "a") as results:
        results.write(json.dumps(rec) + "\n")
    res = c("a 100 MB results.jsonl line: report", 0, "report", "huge-line", "--no-figures")
    size = (c.work / "huge-line" / "report.md").stat().st_size
    c.expect("a 100 MB results.jsonl line", len(res.stderr) < 3000 and size < 100_000,
             f"stderr {len(res.stderr)} chars, report.md {size} bytes")
    c.note(f"stderr {len(res.stderr)} characters, report.md {size} bytes, {c.seconds:.1f} s")
    res = c("a 100 MB results.jsonl line: --resume", 2, "evaluate", "--out", "huge-line",
            "--resume")
    c.expect("a 100 MB results.jsonl line: --resume", len(res.stderr) < 3000,
             f"stderr {len(res.stderr)} chars")


def _only_agents(c: Cases) -> None:
    """Item 4: a function or a class that is no agent is refused before it is called."""
    marker = c.work / "called.marker"
    ev = ("evaluate", "--backend", "serial", "--no-progress", "--no-figures", "--out", "fn")
    for target in ("os:system", "hostile:touch", "hostile:Touchy"):
        (c.work / "fn.toml").write_text(TINY.replace('["random"]', f'["{target}"]'))
        (c.work / "fn-variant.toml").write_text(
            TINY.replace('["random"]', '["x"]') + f'[agent.x]\nagent = "{target}"\n')
        for how, args in (("preset agents", ("fn.toml",)),
                          ("--set agents", ("tiny.toml", "--set", f'agents=["{target}"]')),
                          ("preset variant", ("fn-variant.toml",))):
            name = f"{how} = {target}"
            c(name, 2, *ev, *args, says=("not a class" if target != "hostile:Touchy"
                                         else "without the agent protocol",))
            c.expect(name, not marker.exists() and not (c.work / "fn").exists(),
                     "it was called, or the folder was made")


def _plugins(c: Cases) -> None:
    """Item 4: plug-ins that end or interrupt their process at import, when built or in act."""
    site = c.work / "site"
    install_distribution(site, "riskmpc-zero", {"zero": "p_zero:Agent"}, {"p_zero": PLUGIN_MODULES["p_zero"]})
    install_distribution(site, "riskmpc-hostile", PLUGINS,
             {k: v for k, v in PLUGIN_MODULES.items() if k != "p_zero"})
    p = Cases(c.work, c.failures, site, c.work)
    res = p("riskmpc agents with hostile plug-ins", 1, "agents")
    status = {ln.split()[0]: ln for ln in res.stdout.splitlines()[1:] if ln.strip()}
    for agent in ("exit-import", "kbd-import"):
        p.expect(f"agents: {agent}", f"BROKEN: {PLUGIN_REASONS[agent]}" in status.get(agent, ""),
                 f"listed as {status.get(agent)!r}")
        p.note(status.get(agent, "?"))
    for agent in ("zero", "exit-build", "kbd-act", "random", "nominal"):
        p.expect(f"agents: {agent}", status.get(agent, "").endswith("ok"),
                 f"listed as {status.get(agent)!r}")
    for backend in ("serial", "process"):
        for agent in PLUGINS:
            name, out = f"--agents zero,{agent}: {backend}", f"plug-{agent}-{backend}"
            res = p(name, 1, "evaluate", "tiny.toml", "--agents", f"zero,{agent}",
                    "--backend", backend, "--no-progress", "--no-figures", "--out", out)
            recs = p.records(out)
            zero = sum(r["status"] == "ok" for r in recs.values() if r["agent"] == "zero")
            failed = sum(PLUGIN_REASONS[agent] in str(r.get("error")) for r in recs.values()
                         if r["agent"] == agent)
            p.expect(name, zero == 3 and failed == 3 and "interrupted" not in res.stderr,
                     f"zero ok {zero}/3, {agent} failed with its reason {failed}/3, "
                     f"stderr {res.stderr.strip()[-150:]!r}", "data lost")
    (c.work / "all.toml").write_text('episodes = 1\nmax_steps = 5\nagents = "all"\n')
    res = p('agents = "all" with hostile plug-ins', 1, "evaluate", "all.toml",
            "--no-progress", "--no-figures", "--workers", "2", "--out", "all")
    recs = p.records("all")
    hostile = {r["agent"] for r in recs.values() if r["status"] != "ok"}
    p.expect('agents = "all"', hostile == set(PLUGINS) and len(recs) >= 12,
             f"failed: {sorted(hostile)} of {len(recs)} records", "data lost")
    p.note(f"{len(recs)} records; failed: {sorted(hostile)}; ok: "
           f"{sorted(r['agent'] for r in recs.values() if r['status'] == 'ok')}")


def _code_changes(c: Cases) -> None:
    """Item 5: a module:Class agent edited between a run and its --resume."""
    for command in ("evaluate", "sweep"):
        module = f"editable_{command}"
        (c.work / f"{module}.py").write_text(EDITABLE.format(force=0.0))
        agents = ("--agents", f"{module}:Agent,random")
        out = f"edited-{command}"
        if command == "evaluate":
            _run_in(c, out, *agents)
        else:
            c("sweep with a module:Class agent", 0, *SWEEP, *agents, "--out", out)
        (c.work / f"{module}.py").write_text(EDITABLE.format(force=0.25))
        again = (command, "--out", out) if command == "evaluate" else (*SWEEP, *agents,
                                                                          "--out", out)
        c(f"{command} --resume, the agent's code edited", 2, *again, "--resume",
          says=(f"{module}:Agent",))
        c(f"{command} --resume --force, code edited", 0, *again, "--resume", "--force",
          "--no-progress", "--no-figures")


def _values(c: Cases) -> None:
    """Item 6: values that cannot run, policy files that cannot, reset options."""
    ev = ("evaluate", "tiny.toml", "--backend", "serial", "--no-progress", "--no-figures",
          "--out", "values")
    for override, says in (("env.params=[1e-300, 0.5]", "env.params: a pole mass must be >= "),
                           ("env.params=[0.2, 1e-300]", "env.params: a pole length must be >="),
                           ("env.noise_std=1e-300", "env.noise_std must lie in [1e-06, 1.0]"),
                           ("env.mass_bounds=[1e-300, 0.5]", "env.mass_bounds: a pole mass"),
                           ("env.length_bounds=[1e-300, 1.0]", "env.length_bounds: a pole"),
                           ("env.force_limit=1e300", "env.force_limit must lie in (0, 10000]")):
        c(f"--set {override}", 2, *ev, "--set", override, says=(says,))
    nan = _nan_policy(c.work / "nan-policy.zip")
    for name, path in (("SAC policy with NaN weights", nan),
                       ("SAC policy path that does not exist", c.work / "nowhere.zip")):
        c(name, 2, *ev, "--agents", "sac", "--set", f'agent.sac.path="{path}"',
          says=("agent 'sac': path: ",))
    code = ("import sys, gymnasium as gym, riskmpc.envs\n"
            "env = gym.make('riskmpc/HiddenCartPole-v0')\n"
            "try:\n    env.reset(options=OPTIONS)\n"
            "except ValueError as exc:\n    sys.exit(f'riskmpc env: error: {exc}')\n")
    for options, says in (("[1, 2]", "reset options must be a dict"),
                          ("{'initial_state': 'abcd'}", "options['initial_state'] must be")):
        res = command([sys.executable, "-c", code.replace("OPTIONS", options)], c.work,
                      env=c.env)
        name = f"env.reset(options={options})"
        report_case(name, res, 1, c.failures)
        c.expect(name, says in res.stderr, f"stderr lacks {says!r}")


def _nan_policy(path: Path) -> Path:
    """The shipped SAC policy with every float32 weight NaN, at ``path``."""
    import io
    import zipfile

    from riskmpc.agents.rl.agent import shipped_policy_path

    with zipfile.ZipFile(shipped_policy_path()) as archive:
        members = {n: archive.read(n) for n in archive.namelist()}
    inner = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(members["policy.pth"])) as weights, \
            zipfile.ZipFile(inner, "w") as poisoned:
        for name in weights.namelist():
            data = weights.read(name)
            if "/data/" in name and name.rsplit("/", 1)[1].isdigit():
                data = b"\x00\x00\xc0\x7f" * (len(data) // 4)
            poisoned.writestr(name, data)
    members["policy.pth"] = inner.getvalue()
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tmpfs_cases(work: Path, case: Callable[..., subprocess.CompletedProcess]) -> list[str]:
    """A full disk and a folder made read-only, on a small tmpfs (root only)."""
    if os.geteuid() != 0:
        print("full disk, read-only folder: skipped (they mount a tmpfs: run as root)")
        return []
    mnt = work / "mnt"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=320k", "tmpfs", str(mnt)],
                      check=False).returncode:
        print("full disk, read-only folder: skipped (mount failed)")
        return []
    failures: list[str] = []
    try:
        (work / "many.toml").write_text(TINY.replace("episodes = 3", "episodes = 400"))
        ev = ("evaluate", "many.toml", "--backend", "serial", "--no-progress", "--no-figures",
              "--out", str(mnt / "run"))
        case("full disk during the run", 3, *ev)
        subprocess.run(["mount", "-o", "remount,size=64m", str(mnt)], check=True)
        case("full disk: --resume once there is room", 0, *ev, "--resume")
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        case("read-only folder: --resume", 2, *ev, "--resume")
        case("read-only folder: report", 3, "report", str(mnt / "run"), "--no-figures")
        case("read-only place: new --out", 2, *ev[:-1], str(mnt / "new"))
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
    return failures


def _lost_scheduler(work: Path) -> list[str]:
    """SIGKILL the Dask scheduler mid-run: exit 3, one line; then --resume completes the
    run on the serial backend."""
    failures: list[str] = []
    port = _free_port()
    dask = [str(Path(sys.executable).with_name("dask"))]
    log = open(work / "dask.log", "w")
    procs = [subprocess.Popen(dask + ["scheduler", "--port", str(port), "--no-dashboard"],
                              stdout=log, stderr=log, start_new_session=True)]
    time.sleep(3)
    procs.append(subprocess.Popen(dask + ["worker", f"tcp://127.0.0.1:{port}", "--nworkers",
                                          "1", "--nthreads", "1", "--no-dashboard"],
                                  stdout=log, stderr=log, start_new_session=True))
    (work / "slow.toml").write_text('episodes = 40\nmax_steps = 100\nagents = ["nominal"]\n')
    out = work / "lost"
    run = subprocess.Popen([sys.executable, "-m", "riskmpc.evaluation.cli", "evaluate",
                            "slow.toml", "--backend", "dask", "--scheduler",
                            f"tcp://127.0.0.1:{port}", "--out", str(out), "--no-progress",
                            "--no-figures"], cwd=work, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        results = out / "results.jsonl"
        while run.poll() is None and not (results.exists() and results.read_bytes().count(b"\n") >= 2):
            time.sleep(0.2)
        kept_before = results.read_bytes().count(b"\n") if results.exists() else 0
        os.kill(procs[0].pid, signal.SIGKILL)
        t0 = time.monotonic()
        out_text, err = run.communicate(timeout=300)
        res = subprocess.CompletedProcess(run.args, run.returncode, out_text, err)
        report_case("Dask scheduler killed mid-run", res, 3, failures)
        kept = results.read_bytes().count(b"\n")
        print(f"{'':44s} exit {time.monotonic() - t0:.1f} s after the kill; records kept: "
              f"{kept} (>= {kept_before} before the kill)")
        res = riskmpc("evaluate", "--out", str(out), "--resume", "--backend", "serial",
                      "--no-progress", "--no-figures", cwd=work, timeout=900)
        report_case("... then --resume on the serial backend", res, 0, failures)
        print(f"{'':44s} {res.stdout.strip().splitlines()[-1] if res.stdout.strip() else ''}")
    finally:
        for proc in procs:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()
        if run.poll() is None:
            run.kill()
        log.close()
    return failures


def archive_cases(work: Path, size: int = 2**30) -> list[str]:
    """Each hostile archive read in a fresh process: its message and peak RSS [MB]
    (:func:`riskmpc.agents.rl.archive_bombs.read_archives`); the failed ones."""
    failures: list[str] = []
    for reading in archive_bombs.read_archives(work, size):
        print(f"archive {reading.kind:10s} {reading.path.stat().st_size:>9d} bytes: peak RSS "
              f"{reading.peak_mb:6.1f} MB; {reading.message}", flush=True)
        if reading.failed:
            failures.append(f"archive {reading.kind}")
    return failures


def main() -> None:
    import tempfile

    work = Path(tempfile.mkdtemp(prefix="riskmpc-inputs-"))
    try:
        failures = (issue27_cases(work) if sys.argv[1:] == ["--issue27"]
                    else input_cases(work) + archive_cases(work))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(summary(failures))
    print(f"{len(failures)} case(s) failed: {failures}" if failures else "every case passed")


if __name__ == "__main__":
    main()
