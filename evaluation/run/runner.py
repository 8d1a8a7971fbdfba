"""The paired Monte Carlo run: plan the missing (agent, episode) pairs, run, store."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from riskmpc.evaluation.config.agent_builder import check_agents
from riskmpc.evaluation.config.presets import PresetError, RunConfig, parse_run_config
from riskmpc.evaluation.results import provenance
from riskmpc.evaluation.results.folder_kind import refuse_other_kind
from riskmpc.evaluation.results.store import ResultsStore, StoreError, append_command, read_config
from riskmpc.evaluation.results.trajectory import Trajectory
from riskmpc.evaluation.run import logs, warmup
from riskmpc.evaluation.run.backends import (
    DaskConnection,
    check_backend,
    connect_dask,
    run_tasks,
    start_fork_server,
)
from riskmpc.evaluation.run.episode import Task, iter_tasks, tasks_for
from riskmpc.evaluation.run.time_limit import DEFAULT_TIMEOUT, check_timeout


@dataclass(frozen=True)
class RunResult:
    """What a call of :func:`evaluate` did.

    Attributes:
        out: the results folder.
        ran: episodes run now (ok + failed).
        failed: episodes that failed now.
        skipped: pairs already in the folder (``resume``).
        failed_total: failed records in the folder after the run.
        notes: what the store noticed (a truncated line, duplicates) and broken agents.
    """

    out: Path
    ran: int
    failed: int
    skipped: int
    failed_total: int
    notes: tuple[str, ...]


class RunAborted(RuntimeError):
    """The run stopped on an OS error (a full disk, a folder made read-only) or lost its
    Dask scheduler after its results folder was made: the finished episodes are kept
    there, and ``--resume`` completes the run once the cause is fixed. The message names
    the path or the scheduler's address."""


def os_error_message(exc: OSError, where: Path | None) -> str:
    """One line for an OS error: the path it names (else ``where``, but not for a lost
    connection, whose message names its address), then the cause."""
    path = exc.filename if exc.filename is not None else where
    if isinstance(exc, ConnectionError) and exc.filename is None:
        path = None
    return f"{exc.strerror or exc}" if path is None else f"{path}: {exc.strerror or exc}"


def stored_config(out: Path) -> RunConfig:
    """The :class:`RunConfig` a results folder was made with (its ``config.json``),
    checked as a preset is; :class:`StoreError` naming the file if it does not parse back
    to itself (edited or damaged) or names an agent that is not installed."""
    stored = read_config(out)
    env = dict(stored["env"]) if isinstance(stored["env"], dict) else stored["env"]
    if isinstance(env, dict) and env.get("params", ()) is None:
        env["params"] = "prior"
    raw = {"episodes": stored["episodes"], "seed": stored["seed"],
           "max_steps": stored["max_steps"], "agents": stored["agents"], "env": env,
           "agent": stored.get("agent_configs", {})}
    where = Path(out) / "config.json"
    try:
        config, _ = parse_run_config(str(stored["name"]), raw)
    except PresetError as exc:
        raise StoreError(f"{where}: {exc}") from None
    if config.to_json() != stored:
        raise StoreError(f"{where} is damaged or was edited: it does not read back as a run "
                         "config; restore it or start a new run")
    return config


_RESUME_ANYWAY = ("resumed episodes may differ from the first ones; pass --force to resume "
                  "anyway, or start a new run")


def check_same_code(out: Path, config: RunConfig) -> None:
    """Refuse (:class:`StoreError`) to resume ``out`` with another riskmpc version or git
    commit than its last session recorded in ``provenance.json``, or with an agent whose
    code (:func:`~riskmpc.evaluation.results.provenance.agent_source`) changed since
    (``--force`` skips this)."""
    sessions = provenance.read(out)
    if not sessions:
        return
    last = sessions[-1]
    was = ((last.get("versions") or {}).get("riskmpc"), (last.get("git") or {}).get("commit"))
    now = (provenance.versions()["riskmpc"], (provenance.code_state() or {}).get("commit"))
    if was != now:
        def text(version_commit: tuple[Any, Any]) -> str:
            version, commit = version_commit
            return f"riskmpc {version}" + (f" at commit {commit[:10]}" if commit else "")
        raise StoreError(f"{out} was written by {text(was)} and this is {text(now)}: "
                         + _RESUME_ANYWAY)
    recorded = last.get("agent_sources") or {}
    current = provenance.agent_sources(config.to_json())
    for agent, source in current.items():
        before = recorded.get(agent)
        if before and "sha256" in before and "sha256" in source and before != source:
            raise StoreError(f"{out}: the code of agent {agent!r} ({source['module']}) changed "
                             "since the run was written (its files hash differently): "
                             + _RESUME_ANYWAY)


def evaluate(config: RunConfig, out: Path, *, backend: str = "process",
             workers: int | None = None, scheduler: str | None = None, resume: bool = False,
             progress: bool = True, log: Callable[[str], None] | None = None,
             connect_timeout: float = 10.0, force: bool = False,
             episode_timeout: float | None = DEFAULT_TIMEOUT, command: str = "") -> RunResult:
    """Run every (agent, episode) pair of ``config`` that ``out`` does not hold yet.

    Agent configs are checked first (an invalid one raises
    :class:`~riskmpc.evaluation.config.presets.PresetError` before anything runs); an agent
    that cannot be loaded fails its own episodes. A Dask scheduler is connected to
    (within ``connect_timeout`` s) before ``out`` is made. With ``resume``, ``out`` must
    exist and hold a run of the same config (``config.episodes`` may be larger: the run
    is extended), written by the same riskmpc version and commit unless ``force``;
    without it, ``out`` must not hold a run. An episode that runs longer than
    ``episode_timeout`` seconds (None: no limit) is recorded as failed, "timed out after
    N s", and the run goes on (:mod:`riskmpc.evaluation.run.time_limit`). ``command`` (the
    command line) is appended to ``out/command.txt`` before the first episode.

    Raises:
        FolderKindError: ``out`` is a sweep folder (a ``ValueError``).
        OSError: ``out`` cannot be made or opened (names a file, a read-only place);
            ``ConnectionError``: the Dask scheduler cannot be reached.
        RunAborted: an OS error while the run was writing (see there), or the Dask
            scheduler was lost.
        KeyboardInterrupt: Ctrl-C (or SIGTERM, see :mod:`riskmpc.evaluation.run.interrupts`);
            the workers are stopped and the finished episodes are kept.
    """
    log = log or logs.LOGGER.warning
    check_backend(backend, workers, scheduler)
    episode_timeout = check_timeout(episode_timeout)
    quiet = not (progress and logs.LOGGER.isEnabledFor(logging.INFO))  # the compile notice
    first = tasks_for(config, [(a, 0) for a in config.agents])  # what the warm-up runs
    if backend == "process":  # loads and warms up the agents while the checks run
        with _environment({warmup.TASKS_VARIABLE: warmup.encode_tasks(first),
                           warmup.QUIET_VARIABLE: "1" if quiet else None}):
            start_fork_server([config.agent_class(a) for a in config.agents])
    refuse_other_kind(out, "run")
    broken = check_agents(config)
    if resume and not force:
        check_same_code(out, config)
    dask = connect_dask(scheduler, workers, connect_timeout) if backend == "dask" else None
    try:
        store = (ResultsStore.open(out, config.to_json(), writer=True) if resume
                 else ResultsStore.create(out, config.to_json()))
        notes = store.notes + [f"agent {name!r} cannot run; its episodes fail: {msg}"
                               for name, msg in broken.items()]
        try:
            append_command(store.root, command)  # before the first episode
            if backend == "serial":  # the process backend's fork server warmed up
                warmup.warm_up(first, quiet)
            return _run(config, store, notes, backend, workers, dask, progress, log,
                        episode_timeout, broken)
        except OSError as exc:
            raise RunAborted(f"{os_error_message(exc, store.root)}; the finished episodes "
                             f"are kept in {store.root}: fix that, then complete the run with "
                             "--resume") from exc
        finally:
            store.close()
    finally:
        if dask is not None:
            dask.close()


@contextlib.contextmanager
def _environment(values: dict[str, str | None]) -> Iterator[None]:
    """The environment variables ``values`` set (but those that are None) for the block."""
    given = {k: v for k, v in values.items() if v is not None}
    os.environ.update(given)
    try:
        yield
    finally:
        for name in given:
            os.environ.pop(name, None)


def _run(config: RunConfig, store: ResultsStore, notes: list[str], backend: str,
         workers: int | None, dask: DaskConnection | None, progress: bool,
         log: Callable[[str], None], timeout: float | None,
         broken: dict[str, str]) -> RunResult:
    for note in notes:
        log(note)
    done = store.done()
    ran, failed = drain(iter_tasks(config, missing_pairs(config, done), timeout, broken),
                        sum(1 for _ in missing_pairs(config, done)),
                        lambda record: (store, record), backend, workers, dask, progress, log)
    return RunResult(out=store.root, ran=ran, failed=failed, skipped=len(done),
                     failed_total=len(store.failed()), notes=tuple(notes))


def drain(tasks: Iterable[Task], total: int,
          route: Callable[[dict[str, Any]], tuple[ResultsStore, dict[str, Any]]], backend: str,
          workers: int | None, dask: DaskConnection | None, progress: bool,
          log: Callable[[str], None]) -> tuple[int, int]:
    """Run ``tasks`` (``total`` of them) on ``backend`` and store every outcome as it comes,
    in the store ``route(record)`` names, with the record it returns (a run: its one store;
    a sweep: the cell's); the progress bar, the first error of each agent and, at the end,
    each agent's failure count go to the user. Returns ``(stored, failed)``."""
    ran = 0
    failed_agents: dict[str, int] = {}
    bar = progress_bar(total, progress)
    try:
        with closing(run_tasks(tasks, backend, workers=workers, dask=dask)) as outcomes:
            for outcome in outcomes:
                store, record = route(outcome.record)
                ran += store_outcome(store, record, outcome.trajectory, failed_agents, bar)
    finally:
        bar.close()
    for agent, count in failed_agents.items():
        log(f"{agent}: {count} episode(s) failed")
    return ran, sum(failed_agents.values())


def missing_pairs(config: RunConfig, done: set[tuple[str, int]]) -> Iterator[tuple[str, int]]:
    """The (agent, episode) pairs of ``config`` without a record in ``done``, episode by
    episode (what a resumed run or sweep cell still has to run)."""
    return ((a, e) for e in range(config.episodes) for a in config.agents if (a, e) not in done)


def store_outcome(store: ResultsStore, rec: dict[str, Any], trajectory: Trajectory | None,
                  failed_agents: dict[str, int], bar: Any) -> int:
    """Store one outcome's record and trajectory in ``store``: 1, or 0 for a duplicate.
    Counts failures per agent in ``failed_agents`` and writes the first error of each
    agent (not all) through ``bar``, the :func:`progress_bar`, which it advances."""
    if not store.add(rec, trajectory):
        return 0
    if rec["status"] != "ok":
        failed_agents[rec["agent"]] = failed_agents.get(rec["agent"], 0) + 1
        if failed_agents[rec["agent"]] == 1:
            bar.write(f"{rec['agent']} episode {rec['episode']} failed: {rec['error']}",
                      file=sys.stderr)
    bar.update(1)
    return 1


def progress_bar(total: int, enabled: bool) -> Any:
    """The progress display of ``total`` episodes (:func:`riskmpc.evaluation.run.logs.progress`);
    a silent one when disabled or when nothing is left to run."""
    return logs.progress(total, enabled and total > 0)
