"""Sweeps: one preset run over a grid of values of one or two preset keys.

A sweep is a set of *cells*, one per combination of the swept values; each cell is an
ordinary run (:class:`~riskmpc.evaluation.config.presets.RunConfig`) of every agent on the same
episodes. Every cell keeps the preset's root seed, so episode ``i`` has the same seeds
in every cell (common random numbers): where the swept key leaves the plant's random
draws alone (theta* fixed per cell, an agent setting, a noise level scaling the same
draws) the cells differ only by the key. A swept key is any preset key of
:mod:`riskmpc.evaluation.config.overrides` (``env.params.m``, ``env.noise_std``,
``agent.risk-averse.coverage``, ...); values outside the prior box are allowed (the cell is
marked out of prior).

Layout of the sweep folder ``DIR``::

    sweep.json         what was swept: preset, axes, cells (name, values, in prior);
                       compared on --resume
    command.txt        the command line of each session (first run, then each --resume),
                       written before its first episode
    provenance.json    versions, commit, CPU, start, end and wall time of the sweep's
                       sessions, with the first cell's resolved agent configs
    cells/<name>/      one results folder per cell (riskmpc.evaluation.results.store)
    sweep.csv, sweep.md, heatmaps/   written by riskmpc.evaluation.studies.sweep_report

All cells run through one stream of tasks on one backend (no pause between cells); each
outcome is stored in its cell's folder, where a task that ran twice is ignored, so
``--resume`` runs exactly the missing (cell, agent, episode) triples.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import json
import math
import sys
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from riskmpc.evaluation.config.agent_builder import check_agents
from riskmpc.evaluation.config.bounded_text import loads_json, quote
from riskmpc.evaluation.config.overrides import (
    OverrideError,
    key_path,
    parse_value,
    set_key,
    split_assignment,
)
from riskmpc.evaluation.config.presets import PresetError, RunConfig, parse_run_config
from riskmpc.evaluation.results.folder_kind import refuse_other_kind
from riskmpc.evaluation.results.provenance import SessionRecorder
from riskmpc.evaluation.results.store import (
    ResultsStore,
    StoreError,
    append_command,
    lock_folder,
    write_atomic,
)
from riskmpc.evaluation.run.backends import (
    DaskConnection,
    check_backend,
    connect_dask,
    start_fork_server,
)
from riskmpc.evaluation.run.episode import Task, iter_tasks
from riskmpc.evaluation.run.runner import (
    RunAborted,
    check_same_code,
    drain,
    missing_pairs,
    os_error_message,
)
from riskmpc.evaluation.run.time_limit import DEFAULT_TIMEOUT, check_timeout

INDEX = "sweep.json"
CELLS = "cells"
MAX_AXES = 2  # a heatmap has two axes
#: Default bounds of a sweep (``--max-values``, ``--max-cells`` raise them): values per
#: swept key and cells in all, checked before a value is parsed or a cell planned.
MAX_VALUES, MAX_CELLS = 1_000, 10_000


@dataclass(frozen=True)
class Axis:
    """One swept key and its values, in order."""

    key: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class Cell:
    """One combination of swept values: its folder name, ``{key: value}``, whether its
    fixed theta* lies in the prior box, and its run config."""

    name: str
    values: dict[str, Any]
    in_prior: bool
    config: RunConfig


@dataclass(frozen=True)
class SweepPlan:
    """The checked cells of a sweep and the index written to ``sweep.json``."""

    preset: str
    axes: tuple[Axis, ...]
    cells: tuple[Cell, ...]
    reference: str

    def index(self) -> dict[str, Any]:
        """What ``sweep.json`` holds (and ``--resume`` compares)."""
        return {"preset": self.preset, "reference": self.reference,
                "axes": [{"key": a.key, "values": list(a.values)} for a in self.axes],
                "cells": [{"name": c.name, "values": c.values, "in_prior": c.in_prior}
                          for c in self.cells]}


@dataclass(frozen=True)
class SweepResult:
    """What :func:`run_sweep` did: episodes run now, already present, failed in the folder."""

    out: Path
    ran: int
    skipped: int
    failed_total: int


def parse_grid(text: str, max_values: int = MAX_VALUES) -> Axis:
    """``KEY=LO:HI:N``: N evenly spaced values from LO to HI (both included), N at most
    ``max_values``."""
    key, spec = _assignment(text, "--grid")
    parts = spec.split(":")
    try:
        lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
        if len(parts) != 3:
            raise ValueError
    except (ValueError, IndexError):
        raise PresetError(f"--grid {quote(text)}: expected KEY=LO:HI:N, e.g. "
                          "env.params.m=0.05:0.5:6") from None
    if n < 1 or not (math.isfinite(lo) and math.isfinite(hi)) or (n > 1 and lo == hi):
        raise PresetError(f"--grid {quote(text)}: N must be >= 1 and LO != HI finite numbers")
    _check_count(key, n, max_values)
    # 12 significant digits: 0.05 + 3 * 0.09 is 0.32, not 0.32000000000000006
    return Axis(key, tuple(float(f"{v:.12g}") for v in np.linspace(lo, hi, n)))


def parse_values(text: str, max_values: int = MAX_VALUES) -> Axis:
    """``KEY=a,b,c``: the listed values (each one TOML value or a bare word), at most
    ``max_values`` of them (counted before any is parsed)."""
    key, spec = _assignment(text, "--values")
    _check_count(key, spec.count(",") + 1, max_values)
    try:
        values = tuple(parse_value(v.strip(), key) for v in spec.split(","))
    except OverrideError as exc:
        raise PresetError(str(exc)) from None
    return Axis(key, values)


def _check_count(key: str, n: int, max_values: int) -> None:
    if n > max_values:
        raise PresetError(f"{key}: {n} values, more than the {max_values} a swept key may "
                          "have (raise the bound with --max-values N)")


def check_sweep_size(axes: list[Axis], max_cells: int = MAX_CELLS) -> None:
    """Refuse (:class:`PresetError`) more than ``max_cells`` cells, before any is planned."""
    cells = math.prod(len(a.values) for a in axes)
    if cells > max_cells:
        sizes = " x ".join(str(len(a.values)) for a in axes)
        raise PresetError(f"the sweep has {sizes} = {cells} cells, more than the {max_cells} "
                          "allowed (raise the bound with --max-cells N)")


def _assignment(text: str, option: str) -> tuple[str, str]:
    try:
        key, spec = split_assignment(text, option)
        key_path(key)
    except OverrideError as exc:
        raise PresetError(str(exc)) from None
    return key, spec


def plan_sweep(name: str, raw: dict[str, Any], axes: list[Axis], reference: str = "nominal",
               max_cells: int = MAX_CELLS) -> tuple[SweepPlan, list[str]]:
    """Check every cell of the sweep of preset table ``raw`` over ``axes`` (before anything
    runs; at most ``max_cells`` cells); returns the plan and the warnings. Raises
    :class:`PresetError` naming the cell at fault."""
    if not 1 <= len(axes) <= MAX_AXES:
        raise PresetError(f"a sweep takes one or two swept keys (--grid/--values), got "
                          f"{len(axes)}")
    check_sweep_size(axes, max_cells)
    keys = [a.key for a in axes]
    if len(set(keys)) != len(keys):
        raise PresetError(f"a key is swept twice: {keys}")
    for axis in axes:
        if len(set(map(repr, axis.values))) != len(axis.values):
            raise PresetError(f"{axis.key}: a value is listed twice: {list(axis.values)}")
    cells: list[Cell] = []
    warnings: list[str] = []
    seen: dict[str, str] = {}
    for number, combo in enumerate(itertools.product(*(a.values for a in axes))):
        values = dict(zip(keys, combo, strict=True))
        label = ", ".join(f"{k}={v}" for k, v in values.items())
        table = copy.deepcopy(raw)
        try:
            for key, value in values.items():
                set_key(table, key, value)
            config, notes = parse_run_config(name, table)
        except (OverrideError, PresetError) as exc:
            raise PresetError(f"sweep cell {label}: {exc}") from None
        same = seen.setdefault(json.dumps(config.to_json(), sort_keys=True), label)
        if same != label:
            raise PresetError(f"sweep cells {same} and {label} run the same config: the swept "
                              "key changes nothing for the selected agents")
        warnings += [w for w in notes if w not in warnings]
        cells.append(Cell(_cell_name(number, values), values, _in_prior(config), config))
    agents = cells[0].config.agents
    if reference not in agents:
        raise PresetError(f"--reference {reference!r} is not an agent of the sweep "
                          f"{list(agents)}")
    return SweepPlan(name, tuple(axes), tuple(cells), reference), warnings


def _cell_name(number: int, values: dict[str, Any]) -> str:
    """``003_m=0.23_l=0.4``: a sortable folder name that says what the cell holds."""
    short = "_".join(f"{k.split('.')[-1]}={v}" for k, v in values.items())
    return f"{number:03d}_" + "".join(c if c.isalnum() or c in "=._-" else "-" for c in short)


def _in_prior(config: RunConfig) -> bool:
    """Whether the cell's theta* lies in its prior box (always, when drawn from the prior)."""
    if config.env.params is None:
        return True
    return bool(config.env.model().in_support(np.asarray(config.env.params)))


def run_sweep(plan: SweepPlan, out: Path, *, backend: str = "process",
              workers: int | None = None, scheduler: str | None = None, resume: bool = False,
              progress: bool = True, command: str = "", connect_timeout: float = 10.0,
              log: Callable[[str], None] | None = None,
              episode_timeout: float | None = DEFAULT_TIMEOUT, force: bool = False) -> SweepResult:
    """Run every (cell, agent, episode) of ``plan`` that ``out`` does not hold yet.

    Without ``resume``, ``out`` must not hold a sweep; with it, ``out`` must hold this
    sweep (the same ``sweep.json``), written by the same code (riskmpc's and every agent's,
    :func:`~riskmpc.evaluation.run.runner.check_same_code`) unless ``force``. An episode
    over ``episode_timeout`` seconds is recorded as failed, as in
    :func:`~riskmpc.evaluation.run.runner.evaluate`. A Dask scheduler is connected to
    (within ``connect_timeout`` seconds) before ``out`` is made. Raises what
    :func:`riskmpc.evaluation.run.runner.evaluate` raises (``PresetError``, ``StoreError``,
    ``OSError``, ``RunAborted``, ``KeyboardInterrupt``), with the same meaning.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    check_backend(backend, workers, scheduler)
    refuse_other_kind(Path(out), "sweep")
    episode_timeout = check_timeout(episode_timeout)
    if backend == "process":
        start_fork_server(sorted({c.config.agent_class(a) for c in plan.cells
                                  for a in c.config.agents}))
    broken, notes = _check_cells(plan)
    if resume and not force:
        check_same_code(Path(out), plan.cells[0].config)
    dask = connect_dask(scheduler, workers, connect_timeout) if backend == "dask" else None
    with ExitStack() as stack:
        if dask is not None:
            stack.callback(dask.close)
        _open_index(plan, Path(out), resume)
        stack.callback(lock_folder(Path(out)).close)  # one writer of the sweep at a time
        stores = {}
        for cell in plan.cells:
            stores[cell.name] = _cell_store(Path(out) / CELLS / cell.name, cell.config, resume)
            stack.callback(stores[cell.name].close)
        recorder = SessionRecorder(out, plan.cells[0].config.to_json(), write_atomic)
        stack.callback(recorder.finish)
        for note in [n for s in stores.values() for n in s.notes] + notes:
            log(note)
        try:
            append_command(Path(out), command)  # before the first episode: a kill keeps it
            return _run(plan, Path(out), stores, backend, workers, dask, progress, log,
                        episode_timeout, broken)
        except OSError as exc:
            raise RunAborted(f"{os_error_message(exc, Path(out))}; the finished episodes are "
                             f"kept in {out}: fix that, then complete the sweep with --resume"
                             ) from exc


def _check_cells(plan: SweepPlan) -> tuple[dict[str, dict[str, str]], list[str]]:
    """Build each distinct agent setup once (:func:`check_agents`): ``(cell -> {broken
    agent: why}, notes on them)``."""
    notes: list[str] = []
    checked: dict[str, dict[str, str]] = {}
    broken = {}
    for cell in plan.cells:
        key = repr(cell.config.env.model()) + json.dumps(
            [cell.config.agents, cell.config.agent_configs, cell.config.variants],
            sort_keys=True, default=repr)
        if key not in checked:
            checked[key] = check_agents(cell.config)
        broken[cell.name] = checked[key]
        for name, msg in checked[key].items():
            note = f"agent {name!r} cannot run; its episodes fail: {msg}"
            if note not in notes:
                notes.append(note)
    return broken, notes


def _open_index(plan: SweepPlan, out: Path, resume: bool) -> None:
    index = plan.index()
    path = out / INDEX
    if resume:
        if not path.is_file():
            raise StoreError(f"{out} holds no sweep (no {INDEX}); run `riskmpc sweep ... --out "
                             f"{out}` first")
        try:
            stored = loads_json(path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise StoreError(f"{path} is damaged ({exc}); restore it or choose another "
                             "--out") from None
        if stored != json.loads(json.dumps(index)):
            diff = sorted(k for k in set(stored) | set(index) if stored.get(k) != index.get(k))
            raise StoreError(f"{out} holds another sweep (differs in {diff}); resume with the "
                             "same preset and options, or choose another --out")
        return
    if path.exists() or (out / CELLS).exists():
        raise StoreError(f"{out} already holds a sweep; pass --resume to complete it or "
                         "choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(index, indent=2) + "\n")


def _cell_store(root: Path, config: RunConfig, resume: bool) -> ResultsStore:
    if resume and (root / "config.json").exists():
        return ResultsStore.open(root, config.to_json(), writer=True)
    return ResultsStore.create(root, config.to_json())


def _cell_tasks(plan: SweepPlan, stores: dict[str, ResultsStore], timeout: float | None,
                broken: dict[str, dict[str, str]]) -> Iterator[Task]:
    """The missing tasks, cell by cell, each marked with its cell."""
    for cell in plan.cells:
        keys = missing_pairs(cell.config, stores[cell.name].done())
        for task in iter_tasks(cell.config, keys, timeout, broken.get(cell.name)):
            yield dataclasses.replace(task, cell=cell.name)


def _run(plan: SweepPlan, out: Path, stores: dict[str, ResultsStore], backend: str,
         workers: int | None, dask: DaskConnection | None, progress: bool,
         log: Callable[[str], None], timeout: float | None,
         broken: dict[str, dict[str, str]]) -> SweepResult:
    skipped = sum(len(s.done()) for s in stores.values())
    total = sum(1 for c in plan.cells for _ in missing_pairs(c.config, stores[c.name].done()))

    def route(record: dict[str, Any]) -> tuple[ResultsStore, dict[str, Any]]:
        record = dict(record)
        return stores[record.pop("cell")], record

    ran, _ = drain(_cell_tasks(plan, stores, timeout, broken), total, route, backend, workers, dask,
                   progress, log)
    failed_total = sum(r["status"] != "ok" for s in stores.values() for r in s.records())
    return SweepResult(out=out, ran=ran, skipped=skipped, failed_total=failed_total)
