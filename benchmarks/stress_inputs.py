"""Hostile and clumsy inputs, OS failures and hostile archives: exit code and stderr of each.

Run through ``benchmarks/stress_processes.py --inputs --archives`` (or alone:
``python benchmarks/stress_inputs.py``). Every case runs ``riskmpc`` in a subprocess, as a
user would, and is checked for its documented exit code, one line on stderr and no
traceback. The full-disk and read-only cases mount a small tmpfs (root only; skipped
otherwise), the lost-scheduler case starts ``dask scheduler`` and ``dask worker`` and
kills the scheduler with SIGKILL mid-run. Each archive of
:mod:`riskmpc.agents.rl.archive_bombs` (at the
issue's sizes, 1 GiB) is read in a fresh process whose peak RSS is reported.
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

TINY = 'episodes = 3\nmax_steps = 5\nagents = ["random"]\n'
LINE = "{case:44s} exit {code:>3} (want {want:>3}), {lines} line(s){tb}: {last}"


def riskmpc(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """``riskmpc ARGS`` in ``cwd`` on pipes."""
    return subprocess.run([sys.executable, "-m", "riskmpc.evaluation.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL, check=False)


def report_case(case: str, res: subprocess.CompletedProcess, want: int,
                failures: list[str]) -> None:
    """Print one case's line; a wrong code, a traceback or more than one error line fails."""
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.startswith("riskmpc")]
    tb = ", TRACEBACK" if "Traceback" in res.stderr else ""
    print(LINE.format(case=case, code=res.returncode, want=want, lines=len(lines), tb=tb,
                      last=(lines or res.stderr.strip().splitlines() or [""])[-1][:150]),
          flush=True)
    if res.returncode != want or tb or len(lines) > (1 if want else 0):
        failures.append(case)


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
    failures += _tmpfs_cases(work, case)
    failures += _lost_scheduler(work)
    return failures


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
        failures = input_cases(work) + archive_cases(work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"{len(failures)} case(s) failed: {failures}" if failures else "every case passed")


if __name__ == "__main__":
    main()
