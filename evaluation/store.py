"""The results folder of a run: written as episodes finish, readable at any moment.

Layout of ``DIR``::

    config.json              the resolved run config (compared on --resume)
    provenance.json          versions, commit, CPU, times, resolved agent configs per
                             writing session (riskmpc.evaluation.provenance)
    results.jsonl            one strict-JSON line per finished (agent, episode), NaN -> null
    trajectories/<agent>/episode-00007.npz   its per-step arrays (riskmpc.evaluation.trajectory)
    summary.md, summary.csv, report.md, *.png   written by riskmpc.evaluation.report

Each trajectory is written to a temporary file, fsynced and renamed before its JSON line
is appended, flushed and fsynced; the line is the commit mark. A kill loses only the
episodes in flight; a truncated last line is dropped (and reported) when the folder is
reopened, and its episode runs again on ``--resume``. Records are keyed by (agent,
episode): a second record of a pair (a Dask task that ran twice) is ignored. Files are
created with the permissions the umask gives (0666 & ~umask), as ``open`` would.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from riskmpc.evaluation.provenance import SessionRecorder
from riskmpc.evaluation.trajectory import Trajectory

CONFIG = "config.json"
RESULTS = "results.jsonl"


class StoreError(ValueError):
    """The results folder cannot be used as asked; the message says what to do."""


def strict_json(value: Any) -> str:
    """``value`` as strict JSON on one line: NaN and +-inf become null."""
    return json.dumps(_finite_or_none(value), allow_nan=False, sort_keys=True)


def _umask() -> int:
    """The process's umask (read by setting it and setting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _finish_temporary(tmp: Any, path: Path) -> None:
    """Flush and fsync the open temporary file ``tmp``, give it the permissions a plain
    ``open`` would (tempfile makes it 0600) and rename it to ``path``."""
    tmp.flush()
    os.fsync(tmp.fileno())
    os.chmod(tmp.fileno(), 0o666 & ~_umask())
    tmp.close()
    os.replace(tmp.name, path)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    with tempfile.NamedTemporaryFile("w", dir=path.parent, prefix=f".{path.name}.",
                                     delete=False, encoding="utf-8") as tmp:
        tmp.write(text)
        _finish_temporary(tmp, path)


class ResultsStore:
    """Append-only store of episode results in ``root`` (see the module docstring)."""

    def __init__(self, root: Path, config: dict[str, Any], records: list[dict[str, Any]],
                 notes: list[str], lock: Any = None) -> None:
        self.root = Path(root)
        self.config = config
        self.notes = notes
        self._lock = lock  # held by the one writer; None for readers
        self._session = (SessionRecorder(root, config, write_atomic) if lock is not None
                         else None)
        self._records: dict[tuple[str, int], dict[str, Any]] = {}
        for rec in records:
            self._records.setdefault((rec["agent"], rec["episode"]), rec)

    # --- opening ----------------------------------------------------------------------
    @classmethod
    def create(cls, root: Path, config: dict[str, Any]) -> "ResultsStore":
        """A new store; refuses a folder that already holds results."""
        root = Path(root)
        if (root / RESULTS).exists() or (root / CONFIG).exists():
            raise StoreError(f"{root} already holds a run; pass --resume to complete it or "
                             "choose another --out")
        root.mkdir(parents=True, exist_ok=True)
        lock = _lock(root)
        write_atomic(root / CONFIG, json.dumps(config, indent=2, sort_keys=True) + "\n")
        (root / RESULTS).touch()
        return cls(root, config, [], [], lock)

    @classmethod
    def open(cls, root: Path, config: dict[str, Any] | None = None, *,
             writer: bool = False) -> "ResultsStore":
        """Reopen ``root``: to read it (a report, also of a run in progress) or, with
        ``writer``, to complete it (``--resume``; one writer at a time).

        With ``config``, refuses a folder made with another config. A truncated last
        line is skipped and reported in :attr:`notes`; a writer also cuts it off the file.
        """
        root = Path(root)
        if not (root / CONFIG).is_file():
            raise StoreError(f"{root} is not a riskmpc results folder (no {CONFIG}); run "
                             "`riskmpc evaluate --out DIR` first")
        stored = json.loads((root / CONFIG).read_text(encoding="utf-8"))
        if config is not None and stored != config:
            diff = sorted(k for k in set(stored) | set(config) if stored.get(k) != config.get(k))
            raise StoreError(f"{root} was made with a different config (differs in {diff}); "
                             "resume with the same preset and options, or choose another --out")
        lock = _lock(root) if writer else None
        records, notes = _read_results(root / RESULTS, repair=writer)
        return cls(root, stored, records, notes, lock)

    def close(self) -> None:
        """Record the session's end in ``provenance.json`` and release the writer's lock
        (also released if the process dies)."""
        if self._session is not None:
            self._session.finish()
            self._session = None
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    # --- contents ----------------------------------------------------------------------
    def done(self) -> set[tuple[str, int]]:
        """The (agent, episode) pairs that have a record (ok or failed)."""
        return set(self._records)

    def records(self) -> list[dict[str, Any]]:
        """All records, sorted by (agent, episode)."""
        return [self._records[k] for k in sorted(self._records)]

    def trajectory(self, record: dict[str, Any]) -> Trajectory:
        """The trajectory of an ``ok`` record."""
        with np.load(self.root / record["trajectory"]) as arrays:
            return Trajectory.from_arrays(arrays)

    def add(self, record: dict[str, Any], trajectory: Trajectory | None) -> bool:
        """Persist one finished episode; returns False (and writes nothing) for a duplicate."""
        if self._lock is None:
            raise StoreError("this store was opened for reading; open it with writer=True")
        key = (record["agent"], record["episode"])
        if key in self._records:
            return False
        record = dict(record)
        record["trajectory"] = None
        if trajectory is not None:
            rel = Path("trajectories") / _safe(record["agent"]) / f"episode-{key[1]:05d}.npz"
            _save_npz(self.root / rel, trajectory)
            record["trajectory"] = rel.as_posix()
        line = strict_json(record) + "\n"
        with open(self.root / RESULTS, "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
        self._records[key] = json.loads(line)
        return True


def _lock(root: Path) -> Any:
    """An exclusive lock on ``root/.lock``, or StoreError if another process holds it."""
    fh = open(root / ".lock", "a+")
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on POSIX: no protection
        return fh
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise StoreError(f"another riskmpc evaluate is writing to {root}; wait for it or "
                         "choose another --out") from None
    return fh


def _read_results(path: Path, repair: bool) -> tuple[list[dict[str, Any]], list[str]]:
    data = path.read_bytes() if path.exists() else b""
    notes: list[str] = []
    body, sep, tail = data.rpartition(b"\n")
    if not sep:  # no complete line at all
        body, tail = b"", data
    if tail.strip() and not repair:
        notes.append(f"{path.name}: skipped an incomplete last line ({len(tail)} bytes: an "
                     "episode being written, or cut off when a run stopped)")
    elif tail.strip():
        notes.append(f"{path.name}: dropped a truncated last line ({len(tail)} bytes, an "
                     "episode in flight when the run stopped); it will run again on --resume")
        with open(path, "r+b") as fh:
            fh.truncate(len(body) + len(sep))
            fh.flush()
            os.fsync(fh.fileno())
    records = []
    for number, line in enumerate(body.split(b"\n") if body else [], start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise StoreError(f"{path}: line {number} is not valid JSON ({exc}); the file was "
                             "edited or damaged: remove that line and resume") from None
    keys = [(r["agent"], r["episode"]) for r in records]
    if len(set(keys)) != len(keys):
        notes.append(f"{path.name}: {len(keys) - len(set(keys))} duplicate record(s) ignored")
    return records, notes


def _save_npz(path: Path, trajectory: Trajectory) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()  # in memory first: one write instead of many small seeks
    np.savez(buffer, **trajectory.to_arrays())
    with tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz",
                                     delete=False) as tmp:
        tmp.write(buffer.getbuffer())
        _finish_temporary(tmp, path)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value
