"""Processes and the OS failing: dead workers, plug-ins that exit, signals, OS errors.

The crashing agents of ``test_harness_agents`` are installed as a plug-in; runs
go through the CLI in subprocesses (each in its own session, so that every process of a
run can be found and counted) or through :func:`riskmpc.evaluation.cli.main` here.
"""

from __future__ import annotations

import errno
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from riskmpc.evaluation.cli import main

from .helpers import (
    CRASHING_AGENTS,
    HOSTILE_MODULES,
    HOSTILE_PLUGINS,
    TEST_AGENTS,
    TESTS,
    install_distribution,
    wait_for_lines,
)

pytestmark = pytest.mark.toy_agents  # its runs use toy agents only (conftest.py)

TINY = 'episodes = 2\nmax_steps = 10\n[env]\nparams = "prior"\n'


@pytest.fixture()
def site(tmp_path):
    """A folder with the crashing agents, the harness's test agents and a tiny preset."""
    install_distribution(tmp_path, "riskmpc-crashing", CRASHING_AGENTS)
    install_distribution(tmp_path, "riskmpc-exits-on-import", {"exit-import": "riskmpc_eoi:A"},
                         {"riskmpc_eoi": "raise SystemExit('plug-in says goodbye')\n"})
    install_distribution(tmp_path, "harness-test-agents", TEST_AGENTS)
    (tmp_path / "tiny.toml").write_text(TINY)
    return tmp_path


def _env(site: Path) -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), str(TESTS)]))


def riskmpc(site: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "riskmpc.evaluation.cli", *args], cwd=site,
                          env=_env(site), capture_output=True, text=True, timeout=180)


def records(folder: Path) -> dict[tuple[str, int], dict]:
    lines = (folder / "results.jsonl").read_text().splitlines()
    return {(r["agent"], r["episode"]): r for r in map(json.loads, lines)}


def session_processes(sid: int) -> list[int]:
    """Pids of the live processes in session ``sid`` (Linux /proc; zombies, dead and
    waiting for init to reap them, left out)."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if not entry.name.isdigit() or os.getsid(int(entry.name)) != sid:
                continue
            state = (entry / "stat").read_text().rpartition(")")[2].split()[0]
        except (ProcessLookupError, PermissionError, FileNotFoundError):
            continue
        if state != "Z":
            pids.append(int(entry.name))
    return pids


# --- plug-ins that end their process ----------------------------------------------------
def test_a_worker_that_dies_fails_its_episodes_alone(site):
    res = riskmpc(site, "evaluate", "tiny.toml", "--agents", "zero,exits", "--out", "run",
                  "--workers", "2", "--no-figures", "--no-progress")
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr and "BrokenProcessPool" not in res.stderr
    recs = records(site / "run")
    assert len(recs) == 4 and (site / "run" / "report.md").is_file()
    assert all(recs["zero", e]["status"] == "ok" for e in range(2))
    for e in range(2):
        assert recs["exits", e]["status"] == "error"
        assert recs["exits", e]["error"].startswith("worker died: exit code 3")
        assert recs["exits", e]["theta_true"] == recs["zero", e]["theta_true"]


def test_a_worker_killed_once_is_rerun_and_the_run_completes(site):
    (site / "tiny.toml").write_text(TINY + f'[agent.killed-once]\nmarker = "{site / "m"}"\n')
    res = riskmpc(site, "evaluate", "tiny.toml", "--agents", "zero,killed-once", "--out", "run",
                  "--workers", "2", "--no-figures", "--no-progress")
    assert res.returncode == 0, res.stderr
    assert (site / "m").exists()  # it was killed once
    recs = records(site / "run")
    for e in range(2):
        assert recs["killed-once", e]["status"] == "ok"
        assert recs["killed-once", e]["metrics"]["total_cost"] == \
            recs["zero", e]["metrics"]["total_cost"]


@pytest.mark.parametrize("backend", [pytest.param("serial", marks=pytest.mark.slow), "process"])
def test_system_exit_in_act_fails_the_episode(site, backend):
    res = riskmpc(site, "evaluate", "tiny.toml", "--agents", "zero,system-exits", "--out", "run",
                  "--backend", backend, "--no-figures", "--no-progress")
    assert res.returncode == 1, res.stderr
    recs = records(site / "run")
    assert {recs["system-exits", e]["error"] for e in range(2)} == {"SystemExit: 4"}
    assert all(recs["zero", e]["status"] == "ok" for e in range(2))


@pytest.mark.slow  # long: runs in CI's slow pass (pytest -m slow)
def test_system_exit_at_import_fails_the_plugin_alone(site):
    res = riskmpc(site, "agents")
    assert res.returncode == 1
    line = next(l for l in res.stdout.splitlines() if l.startswith("exit-import"))
    assert "BROKEN: SystemExit: plug-in says goodbye" in line
    assert any(l.startswith("random") and l.endswith("ok") for l in res.stdout.splitlines())
    res = riskmpc(site, "evaluate", "tiny.toml", "--agents", "zero,exit-import", "--out", "run",
                  "--no-figures", "--no-progress")
    assert res.returncode == 1 and "Traceback" not in res.stderr
    recs = records(site / "run")
    assert "SystemExit: plug-in says goodbye" in recs["exit-import", 0]["error"]
    assert recs["zero", 0]["status"] == "ok"


@pytest.fixture()
def hostile_site(site):
    install_distribution(site, "riskmpc-hostile", HOSTILE_PLUGINS, HOSTILE_MODULES)
    (site / "riskmpc_exits_on_import-0.0.dist-info" / "entry_points.txt").unlink()  # its name
    return site


def test_riskmpc_agents_lists_plugins_that_end_or_interrupt_their_import_as_broken(hostile_site):
    res = riskmpc(hostile_site, "agents")
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    status = {line.split()[0]: line for line in res.stdout.splitlines()[1:]}
    assert status["exit-import"].endswith(
        "BROKEN: the process ended (exit code 7) while importing p_exit_import:A")
    assert status["kbd-import"].endswith("BROKEN: KeyboardInterrupt")
    for name in ("random", "zero", "exit-build", "kbd-act"):  # importing them is fine
        assert status[name].endswith("ok"), status[name]


@pytest.mark.parametrize("backend", ["serial", "process", pytest.param("dask", marks=pytest.mark.slow)])
def test_a_plugin_that_ends_or_interrupts_its_process_fails_alone(hostile_site, backend):
    """``os._exit`` and ``KeyboardInterrupt`` at import, ``os._exit`` when built, and
    ``KeyboardInterrupt`` in ``act``: each fails its own episodes, with its reason, on
    every backend; the other agent runs and the command ends with exit code 1."""
    if backend == "dask":
        pytest.importorskip("distributed")
    res = riskmpc(hostile_site, "evaluate", "tiny.toml", "--agents",
                  "zero,exit-import,kbd-import,exit-build,kbd-act", "--out", "run",
                  "--backend", backend, "--no-figures", "--no-progress")
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr and "interrupted" not in res.stderr, res.stderr
    recs = records(hostile_site / "run")
    assert len(recs) == 10 and (hostile_site / "run" / "report.md").is_file()
    assert all(recs["zero", e]["status"] == "ok" for e in range(2))
    reasons = {"exit-import": "the process ended (exit code 7) while importing p_exit_import:A",
               "kbd-import": "failed to load: KeyboardInterrupt",
               "exit-build": "the process ended (exit code 5) while building agent 'exit-build'",
               "kbd-act": "KeyboardInterrupt"}
    for agent, reason in reasons.items():
        for e in range(2):
            assert recs[agent, e]["status"] == "error" and reason in recs[agent, e]["error"]


def test_a_plain_keyboard_interrupt_under_the_command_line_is_the_plugins_own():
    from riskmpc.agents.registry import is_interrupt
    from riskmpc.evaluation.run.interrupts import Interrupted, handling_signals

    with handling_signals():  # what riskmpc's main() runs under
        assert not is_interrupt(KeyboardInterrupt())  # raised by code, not by a signal
        assert is_interrupt(Interrupted(signal.SIGINT)) and is_interrupt(Interrupted(signal.SIGTERM))
    assert is_interrupt(KeyboardInterrupt())  # Python's own handler: it may be Ctrl-C


def test_keyboard_interrupt_of_a_plugin_fails_it_only_in_a_worker(monkeypatch):
    from riskmpc.agents.registry import is_interrupt
    from riskmpc.evaluation.run import workers

    assert is_interrupt(KeyboardInterrupt()) and not is_interrupt(SystemExit(1))
    monkeypatch.setattr("multiprocessing.parent_process", lambda: object())  # as in a worker
    assert not is_interrupt(KeyboardInterrupt())
    assert workers.describe_exit(-9) == "signal 9 (SIGKILL)"
    assert workers.describe_exit(3) == "exit code 3"


# --- the pool ---------------------------------------------------------------------------
def test_the_pool_takes_few_tasks_ahead():
    from riskmpc.evaluation.config.presets import parse_run_config
    from riskmpc.evaluation.run.backends import fork_context
    from riskmpc.evaluation.run.episode import iter_tasks
    from riskmpc.evaluation.run.workers import DEPTH, run_pool

    config, _ = parse_run_config("t", {"episodes": 40, "max_steps": 5, "agents": ["random"]})
    taken = []

    def tasks():
        for task in iter_tasks(config, (("random", e) for e in range(40))):
            taken.append(task.episode)
            yield task

    ahead = []
    for n, outcome in enumerate(run_pool(tasks(), fork_context(), 2), start=1):
        assert outcome.record["status"] == "ok"
        ahead.append(len(taken) - n)
    assert len(ahead) == 40 and max(ahead) <= 2 * DEPTH


def test_parallel_calls_keep_the_order_and_raise_the_first_error():
    from riskmpc.evaluation.run.backends import parallel_calls

    calls = [(math.sqrt, 9.0), (math.hypot, 3.0, 4.0), (math.sqrt, 1.0), (max, 2, 7)]
    assert parallel_calls(calls, 2) == parallel_calls(calls, 1) == [3.0, 5.0, 1.0, 7]
    assert parallel_calls([], 2) == []
    with pytest.raises(ValueError, match="invalid literal for int"):
        parallel_calls([(int, "1"), (int, "2"), (int, "x"), (int, "4")], 2)


# --- signals ----------------------------------------------------------------------------
def _start_run(site: Path, out: str, gate_after: int = 3) -> subprocess.Popen:
    """A process-backend run, in a session of its own, that cannot end by itself: its
    swingup episodes from ticket ``gate_after`` on wait for a gate nobody opens."""
    (site / f"{out}.toml").write_text(
        'episodes = 6\nagents = ["swingup", "random"]\n[env]\nparams = "prior"\n'
        f'[agent.swingup]\ngate = "{site / (out + "-gate")}"\ngate_after = {gate_after}\n')
    return subprocess.Popen([sys.executable, "-m", "riskmpc.evaluation.cli", "evaluate",
                             f"{out}.toml", "--out", out, "--workers", "2", "--no-progress",
                             "--no-figures"], cwd=site, env=_env(site),
                            start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("signum, code, group", [(signal.SIGTERM, 143, False),
                                                 (signal.SIGINT, 130, True)])
def test_sigterm_and_sigint_stop_cleanly(site, signum, code, group):
    """SIGTERM to the run's process (as ``timeout`` sends it) and SIGINT to its process
    group (Ctrl-C): one line, the code, within 2 s, no process left, results kept
    (``--resume`` after a kill is tested in ``test_harness``)."""
    proc = _start_run(site, "run")
    wait_for_lines(site / "run" / "results.jsonl", 1, proc)
    sent = time.monotonic()
    (os.killpg if group else os.kill)(proc.pid, signum)
    out, err = proc.communicate(timeout=10)  # returns once no process holds the pipes
    assert time.monotonic() - sent < 2.0
    assert proc.returncode == code, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert f"interrupted ({signal.Signals(signum).name})" in err and "--resume" in err
    time.sleep(0.5)
    assert session_processes(proc.pid) == []
    assert len(records(site / "run")) >= 1


def test_ctrl_c_during_start_up_is_one_line(site):
    """Ctrl-C once the run has started its fork server (the parent is past its imports; the
    server preloads the agents) and before any episode can end (every swingup episode
    waits for the gate)."""
    proc = _start_run(site, "run", gate_after=0)
    while len(session_processes(proc.pid)) < 2:  # the parent and its fork server
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 130, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    time.sleep(0.5)
    assert session_processes(proc.pid) == []


def test_two_signals_at_once_are_one_interrupt_without_a_race_message(monkeypatch):
    """SIGINT and SIGTERM caught together (a SIGTERM 1 ms after Ctrl-C): the first raises,
    the second does nothing, and Python prints no "Signal 15 ignored due to race condition"
    (its handler was ``SIG_IGN``)."""
    from riskmpc.evaluation.run.interrupts import SIGNALS, Interrupted, handling_signals

    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: unraisable.append(str(u.exc_value)))
    before = {sig: signal.getsignal(sig) for sig in SIGNALS}
    try:
        with pytest.raises(Interrupted) as stopped, handling_signals():
            signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGTERM)
            signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)  # both caught at once
            time.sleep(5)
        ignored = [signal.getsignal(sig) for sig in SIGNALS]
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)
    assert stopped.value.signum == signal.SIGINT and unraisable == []
    # SIG_IGN to the exit: Python's finalization resets a Python handler to SIG_DFL, so a
    # no-op handler left in place let a late signal kill the exiting process (exit -15)
    assert ignored == [signal.SIG_IGN] * 2


def test_lifeline_exits_a_process_whose_parent_is_already_gone():
    code = ("from riskmpc.evaluation.run.lifeline import die_with_parent; die_with_parent(1); "
            "print('alive')")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 1 and res.stdout == ""


def test_signal_handlers_are_restored_after_a_command(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    assert main(["evaluate", "nopreset"]) == 2
    assert {sig: signal.getsignal(sig) for sig in before} == before


@pytest.mark.slow
def test_kill_9_of_the_parent_leaves_no_process(site):
    """``kill -9`` of the run's process mid-run: its workers, fork server and resource
    tracker exit too, and the pipes it shared with them close (``| cat`` returns)."""
    for trial in range(3):
        proc = _start_run(site, f"run{trial}")
        wait_for_lines(site / f"run{trial}" / "results.jsonl", 1 + 2 * trial, proc)
        assert len(session_processes(proc.pid)) >= 4  # parent, tracker, server, workers
        proc.kill()
        sent = time.monotonic()
        proc.communicate(timeout=10)
        assert time.monotonic() - sent < 5.0
        time.sleep(1.0)
        assert session_processes(proc.pid) == []


# --- OS errors and exit codes -------------------------------------------------------------
def test_out_naming_a_file_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("x")
    assert main(["evaluate", "--agents", "random", "--episodes", "1", "--out", "afile/run",
                 "--backend", "serial", "--no-figures", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "afile" in err and "Traceback" not in err


def test_a_full_disk_during_the_run_exits_3_and_resume_completes(tmp_path, monkeypatch,
                                                                 capsys):
    from riskmpc.evaluation.results.store import ResultsStore

    monkeypatch.chdir(tmp_path)
    original = ResultsStore.add
    calls = []

    def add(self, record, trajectory):
        calls.append(record["episode"])
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return original(self, record, trajectory)

    monkeypatch.setattr(ResultsStore, "add", add)
    args = ["evaluate", "--agents", "random", "--episodes", "3", "--out", "run", "--backend",
            "serial", "--no-figures", "--no-progress"]
    assert main(args) == 3
    err = capsys.readouterr().err
    assert "run: No space left on device" in err and "--resume" in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert main(args + ["--resume"]) == 0
    assert len(records(tmp_path / "run")) == 3


def test_debug_shows_the_traceback(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(OSError):
        main(["evaluate", "--agents", "random", "--out", "afile/run", "--debug"])


def test_exit_codes_are_documented(capsys):
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for code in ("0 every episode ran", "1 some episode failed", "2 invalid input",
                 "3 stopped by an OS error", "130 Ctrl-C (SIGINT), 143 SIGTERM"):
        assert code in text


def test_a_signal_that_breaks_a_clean_up_is_still_the_signal(tmp_path, capsys):
    """SIGTERM inside ``np.savez``'s ZIP writer: closing the archive then raises
    ``ValueError`` ("Can't close the ZIP file while there is an open writing handle"),
    which must stop the run as the signal (143, one line), not as bad input (2)."""
    import argparse
    import zipfile

    from riskmpc.evaluation.commands.evaluate import run_and_report
    from riskmpc.evaluation.run.interrupts import Interrupted, interrupt_behind

    held = []  # the members being written when the signal comes, closed at the end

    def run():
        with zipfile.ZipFile(tmp_path / "t.npz", "w") as archive:
            held.append((archive, archive.open("x", "w")))
            raise Interrupted(signal.SIGTERM)

    with pytest.raises(ValueError) as broken:
        run()
    assert isinstance(interrupt_behind(broken.value), Interrupted)
    assert interrupt_behind(ValueError("plain")) is None
    args = argparse.Namespace(debug=False)
    result, code = run_and_report("evaluate", "run", args, tmp_path, "config.json", run,
                                  lambda: "")
    assert (result, code) == (None, 143)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "interrupted (SIGTERM); nothing ran" in err
    for archive, member in held:
        member.close()
        archive.close()
