"""The paired Monte Carlo run: plan the missing (agent, episode) pairs, run, store."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from riskmpc.evaluation.agent_builder import check_agents
from riskmpc.evaluation.backends import check_backend, run_tasks, start_fork_server
from riskmpc.evaluation.episode import iter_tasks
from riskmpc.evaluation import logs
from riskmpc.evaluation.presets import RunConfig
from riskmpc.evaluation.store import ResultsStore
from riskmpc.evaluation.trajectory import Trajectory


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
    """The run stopped on an OS error (a full disk, a folder made read-only) after its
    results folder was made: the finished episodes are kept there, and ``--resume``
    completes the run once the cause is fixed. The message names the path."""


def os_error_message(exc: OSError, where: Path | None) -> str:
    """One line for an OS error: the path it names (else ``where``), then the cause."""
    path = exc.filename if exc.filename is not None else where
    return f"{exc.strerror or exc}" if path is None else f"{path}: {exc.strerror or exc}"


def evaluate(config: RunConfig, out: Path, *, backend: str = "process",
             workers: int | None = None, scheduler: str | None = None, resume: bool = False,
             progress: bool = True, log: Callable[[str], None] | None = None) -> RunResult:
    """Run every (agent, episode) pair of ``config`` that ``out`` does not hold yet.

    Agent configs are checked first (an invalid one raises
    :class:`~riskmpc.evaluation.presets.PresetError` before anything runs); an agent
    that cannot be loaded fails its own episodes. With ``resume``, ``out`` must exist
    and hold a run of the same config; without it, ``out`` must not hold a run.

    Raises:
        OSError: ``out`` cannot be made or opened (names a file, a read-only place).
        RunAborted: an OS error while the run was writing (see there).
        KeyboardInterrupt: Ctrl-C (or SIGTERM, see :mod:`riskmpc.evaluation.interrupts`);
            the workers are stopped and the finished episodes are kept.
    """
    log = log or logs.LOGGER.warning
    check_backend(backend, workers, scheduler)
    if backend == "process":  # loads the agents in the background while the checks run
        start_fork_server(list(config.agents))
    broken = check_agents(config)
    store = (ResultsStore.open(out, config.to_json(), writer=True) if resume
             else ResultsStore.create(out, config.to_json()))
    notes = store.notes + [f"agent {name!r} cannot run; its episodes fail: {msg}"
                           for name, msg in broken.items()]
    try:
        return _run(config, store, notes, backend, workers, scheduler, progress, log)
    except OSError as exc:
        raise RunAborted(f"{os_error_message(exc, store.root)}; the finished episodes are "
                         f"kept in {store.root}: fix that, then complete the run with --resume"
                         ) from exc
    finally:
        store.close()


def _run(config: RunConfig, store: ResultsStore, notes: list[str], backend: str,
         workers: int | None, scheduler: str | None, progress: bool,
         log: Callable[[str], None]) -> RunResult:
    for note in notes:
        log(note)
    done = store.done()
    ran = 0
    failed_agents: dict[str, int] = {}
    bar = _progress(sum(1 for _ in _missing(config, done)), progress)
    try:
        with closing(run_tasks(iter_tasks(config, _missing(config, done)), backend,
                               workers=workers, scheduler=scheduler)) as outcomes:
            for outcome in outcomes:
                ran += _store(store, outcome.record, outcome.trajectory, failed_agents, bar)
    finally:
        bar.close()
    for agent, count in failed_agents.items():
        log(f"{agent}: {count} episode(s) failed")
    failed_total = sum(r["status"] != "ok" for r in store.records())
    return RunResult(out=store.root, ran=ran, failed=sum(failed_agents.values()),
                     skipped=len(done), failed_total=failed_total, notes=tuple(notes))


def _missing(config: RunConfig, done: set[tuple[str, int]]) -> Iterator[tuple[str, int]]:
    """The (agent, episode) pairs of ``config`` without a record, episode by episode."""
    return ((a, e) for e in range(config.episodes) for a in config.agents if (a, e) not in done)


def _store(store: ResultsStore, rec: dict[str, Any], trajectory: Trajectory | None,
           failed_agents: dict[str, int], bar: Any) -> int:
    """Store one outcome (1) or skip a duplicate (0); the first error of each agent is
    written out, not all."""
    if not store.add(rec, trajectory):
        return 0
    if rec["status"] != "ok":
        failed_agents[rec["agent"]] = failed_agents.get(rec["agent"], 0) + 1
        if failed_agents[rec["agent"]] == 1:
            bar.write(f"{rec['agent']} episode {rec['episode']} failed: {rec['error']}",
                      file=sys.stderr)
    bar.update(1)
    return 1


def _progress(total: int, enabled: bool) -> Any:
    return logs.progress(total, enabled and total > 0)
