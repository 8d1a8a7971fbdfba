"""The results folder of a run: written as episodes finish, readable at any moment.

Layout of ``DIR``::

    config.json              the resolved run config (compared on --resume)
    provenance.json          versions, commit, CPU, times, resolved agent configs per
                             writing session (riskmpc.evaluation.results.provenance)
    command.txt              the command line of each writing session (``riskmpc evaluate``,
                             then each --resume), written before its first episode
    results.jsonl            one strict-JSON line per finished (agent, episode), NaN -> null
    trajectories/<agent>/episode-00007.npz   its per-step arrays (riskmpc.evaluation.results.trajectory)
    summary.md, summary.csv, report.md, *.png   written by riskmpc.evaluation.report.report

Each trajectory is written to a temporary file, fsynced and renamed (and the folder
fsynced) before its JSON line is appended, flushed and fsynced; the line is the commit
mark. A kill loses only the episodes in flight; a truncated last line is dropped (and
reported) when the folder is reopened, and its episode runs again on ``--resume``.
Records are keyed by (agent, episode): a second record of a pair (a Dask task that ran
twice) is ignored. Files are created with the permissions the umask gives
(0666 & ~umask), as ``open`` would.

Every line is checked as a record of *this* run (:func:`check_record`): an agent of the
config, an episode index below its ``episodes``, the seeds the root seed gives that
episode, a status, and for an ``ok`` record its metrics and the trajectory path the store
itself writes (so no record can point outside the folder). A reader (the report) skips a
line that fails and lists it in :attr:`ResultsStore.notes`; a writer (``--resume``)
refuses the folder, naming the file and line. A writer also checks that each ``ok``
record's trajectory opens (:meth:`ResultsStore.check_trajectory`: its zip directory, not
its bytes): a record whose file is missing or damaged is dropped from ``results.jsonl``
(rewritten through a temporary file) and its episode runs again.
``results.jsonl`` and ``config.json`` are never followed through a symbolic link, and
trajectories are read only inside the folder. The store keeps the (agent, episode) keys in
memory, not the records: :meth:`ResultsStore.records` reads the file when called.
"""

from __future__ import annotations

import io
import json
import math
import os
import shlex
import sys
import tempfile
import zipfile
from collections.abc import Iterator
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from riskmpc.evaluation.config.bounded_text import NestingError, loads_json, shorten
from riskmpc.evaluation.results.provenance import SessionRecorder
from riskmpc.evaluation.results.records import TRAJECTORIES, check_record, trajectory_path
from riskmpc.evaluation.results.trajectory import VECTOR_DIAGNOSTICS, Trajectory
from riskmpc.evaluation.results.trajectory_file import TrajectoryFileError, read_trajectory

CONFIG = "config.json"
COMMANDS = "command.txt"
RESULTS = "results.jsonl"
#: The ``.npz`` members every trajectory file has (older files lack vector diagnostics).
_NEEDED_ARRAYS = frozenset(f"{f.name}.npy" for f in fields(Trajectory)
                           if f.name not in VECTOR_DIAGNOSTICS)
#: Temporary files a writer leaves when it is killed mid-write (removed on reopening).
_STALE = (".config.json.*", ".provenance.json.*", f".{RESULTS}.*",
          f"{TRAJECTORIES}/*/.episode-*.npz")


class StoreError(ValueError):
    """The results folder cannot be used as asked; the message says what to do."""


class TrajectoryError(StoreError):
    """A record's trajectory file is missing, damaged or outside the folder."""


def strict_json(value: Any) -> str:
    """``value`` as strict JSON on one line: NaN and +-inf become null."""
    return json.dumps(_finite_or_none(value), allow_nan=False, sort_keys=True)


def _umask() -> int:
    """The process's umask (read by setting it and setting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _fsync_folder(folder: Path) -> None:
    """Make a rename or a new entry in ``folder`` durable."""
    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _finish_temporary(tmp: Any, path: Path) -> None:
    """Flush and fsync the open temporary file ``tmp``, give it the permissions a plain
    ``open`` would (tempfile makes it 0600), rename it to ``path`` and fsync the folder."""
    tmp.flush()
    os.fsync(tmp.fileno())
    os.chmod(tmp.fileno(), 0o666 & ~_umask())
    tmp.close()
    os.replace(tmp.name, path)
    _fsync_folder(path.parent)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    with tempfile.NamedTemporaryFile("w", dir=path.parent, prefix=f".{path.name}.",
                                     delete=False, encoding="utf-8") as tmp:
        tmp.write(text)
        _finish_temporary(tmp, path)


def append_command(root: Path, command: str) -> None:
    """Append ``command`` (one line; nothing if empty) to ``root/command.txt``, fsynced:
    the command of each writing session, written before its first episode."""
    if not command:
        return
    with open(Path(root) / COMMANDS, "a", encoding="utf-8") as fh:
        fh.write(command.replace("\n", " ") + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def read_config(root: Path) -> dict[str, Any]:
    """The stored run config of ``root`` (``config.json``), or :class:`StoreError` naming
    the file when it is missing, a symbolic link, not UTF-8 JSON or not a run config."""
    path = Path(root) / CONFIG
    if path.is_symlink():
        raise StoreError(f"{path} is a symbolic link; a results folder holds its own "
                         f"{CONFIG}: copy the run instead of linking its files")
    if not path.is_file():
        raise StoreError(f"{root} is not a riskmpc results folder (no {CONFIG}); run "
                         "`riskmpc evaluate --out DIR` first")
    try:
        stored = loads_json(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, NestingError) as exc:
        raise StoreError(f"{path} is damaged ({exc}); the run's config cannot be read: "
                         "restore the file or start a new run") from None
    needed = {"agents", "episodes", "seed", "env", "max_steps", "name"}
    if not isinstance(stored, dict) or not needed <= set(stored):
        raise StoreError(f"{path} is damaged: not a run config (needs the keys "
                         f"{sorted(needed)}); restore the file or start a new run")
    return stored


class ResultsStore:
    """Append-only store of episode results in ``root`` (see the module docstring)."""

    def __init__(self, root: Path, config: dict[str, Any], keys: set[tuple[str, int]],
                 failed: set[tuple[str, int]], notes: list[str], lock: Any = None) -> None:
        self.root = Path(root)
        self.config = config
        self.notes = notes
        self._lock = lock  # held by the one writer; None for readers
        self._session = (SessionRecorder(root, config, write_atomic) if lock is not None
                         else None)
        self._keys = keys
        self._failed = failed

    # --- opening ----------------------------------------------------------------------
    @classmethod
    def create(cls, root: Path, config: dict[str, Any]) -> ResultsStore:
        """A new store; refuses a folder that already holds results."""
        root = Path(root)
        if any(os.path.lexists(root / name) for name in (RESULTS, CONFIG)):
            raise StoreError(f"{root} already holds a run; pass --resume to complete it or "
                             "choose another --out")
        root.mkdir(parents=True, exist_ok=True)
        lock = lock_folder(root)
        write_atomic(root / CONFIG, json.dumps(config, indent=2, sort_keys=True) + "\n")
        os.close(_open_results(root, os.O_CREAT | os.O_WRONLY))
        return cls(root, config, set(), set(), [], lock)

    @classmethod
    def open(cls, root: Path, config: dict[str, Any] | None = None, *,
             writer: bool = False) -> ResultsStore:
        """Reopen ``root``: to read it (a report, also of a run in progress) or, with
        ``writer``, to complete it (``--resume``; one writer at a time).

        With ``config``, refuses a folder made with another config, except that a writer
        may raise ``episodes`` (extending a run: ``config.json`` is rewritten). A truncated
        last line is skipped and reported in :attr:`notes`; a writer also cuts it off the
        file, removes stale temporary files and drops records whose trajectory does not
        open (their episodes run again). An invalid line is skipped and noted by a
        reader and refused (:class:`StoreError` naming the line) by a writer.
        """
        root = Path(root)
        stored = read_config(root)
        if config is not None and stored != config:
            _check_same_run(root, stored, config, extend=writer)
        lock = lock_folder(root) if writer else None
        try:
            if writer:
                _refuse_links_out(root)
                _remove_stale(root)
            keys, failed, notes = _scan(root, stored, writer)
            if writer and config is not None and stored != config:  # more episodes
                write_atomic(root / CONFIG, json.dumps(config, indent=2, sort_keys=True) + "\n")
                stored = config
        except BaseException:
            if lock is not None:
                lock.close()
            raise
        return cls(root, stored, keys, failed, notes, lock)

    def close(self) -> None:
        """Record the session's end in ``provenance.json`` and release the writer's lock
        (also released if the process dies). If the end cannot be written (a full disk:
        the error that stopped the run), the session stays without one, which
        ``provenance.json`` reads as "stopped before it closed the folder"."""
        try:
            if self._session is not None:
                session, self._session = self._session, None
                session.finish()
        except OSError:
            pass
        finally:
            if self._lock is not None:
                self._lock.close()
                self._lock = None

    # --- contents ----------------------------------------------------------------------
    def done(self) -> set[tuple[str, int]]:
        """The (agent, episode) pairs that have a record (ok or failed)."""
        return set(self._keys)

    def failed(self) -> set[tuple[str, int]]:
        """The (agent, episode) pairs whose record is a failure."""
        return set(self._failed)

    def records(self) -> list[dict[str, Any]]:
        """All valid records, sorted by (agent, episode), read from ``results.jsonl`` now
        (the first record of a pair; invalid lines skipped)."""
        found: dict[tuple[str, int], dict[str, Any]] = {}
        for _, rec, problem in _lines(self.root / RESULTS, self.config):
            if problem is None:
                found.setdefault((rec["agent"], rec["episode"]), rec)
        return [found[k] for k in sorted(found)]

    def trajectory(self, record: dict[str, Any]) -> Trajectory:
        """The trajectory of an ``ok`` record; :class:`TrajectoryError` (naming the file)
        if it is missing, damaged, not a trajectory of this run's shapes and sizes or
        reached through a link out of the folder."""
        path = self._inside(record["trajectory"])
        try:  # checked before it takes memory (riskmpc.evaluation.results.trajectory_file)
            return read_trajectory(path, int(self.config["max_steps"]))
        except TrajectoryFileError as exc:
            raise TrajectoryError(str(exc)) from None

    def check_trajectory(self, record: dict[str, Any]) -> None:
        """Check, cheaply, that the trajectory of an ``ok`` record opens: a zip inside the
        folder whose directory lists the arrays a trajectory needs (their bytes are
        checked when :meth:`trajectory` reads them). :class:`TrajectoryError` if not."""
        path = self._inside(record["trajectory"])
        try:
            with zipfile.ZipFile(path) as archive:
                missing = _NEEDED_ARRAYS - set(archive.namelist())
        except (OSError, zipfile.BadZipFile) as exc:
            cause = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
            raise TrajectoryError(f"{path}: {type(exc).__name__}: {cause}") from None
        if missing:
            raise TrajectoryError(f"{path}: no {sorted(missing)}")

    def add(self, record: dict[str, Any], trajectory: Trajectory | None) -> bool:
        """Persist one finished episode; returns False (and writes nothing) for a duplicate."""
        if self._lock is None:
            raise StoreError("this store was opened for reading; open it with writer=True")
        key = (record["agent"], record["episode"])
        if key in self._keys:
            return False
        record = dict(record)
        record["trajectory"] = None
        if trajectory is not None:
            rel = trajectory_path(*key)
            _save_npz(self._inside(rel, must_exist=False), trajectory)
            record["trajectory"] = rel
        line = strict_json(record) + "\n"
        fd = _open_results(self.root, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
        with open(fd, "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
        self._keys.add(key)
        if record["status"] != "ok":
            self._failed.add(key)
        return True

    def _inside(self, rel: str, must_exist: bool = True) -> Path:
        """``root / rel``, refusing a path that leaves the folder (``..``, a link)."""
        root = self.root.resolve()
        path = self.root / rel
        target = path.resolve() if must_exist else path.parent.resolve() / path.name
        if Path(rel).is_absolute() or not target.is_relative_to(root):
            raise TrajectoryError(f"{path}: leads out of the results folder {self.root}")
        return path


def _check_same_run(root: Path, stored: dict[str, Any], config: dict[str, Any],
                    extend: bool) -> None:
    """Refuse ``config`` for the folder of ``stored`` unless it only raises ``episodes``
    (and ``extend``)."""
    diff = sorted(k for k in set(stored) | set(config) if stored.get(k) != config.get(k))
    if extend and diff == ["episodes"] and config["episodes"] > stored["episodes"]:
        return
    raise StoreError(f"{root} was made with a different config (differs in {diff}); "
                     "resume with the same preset and options, or choose another --out")


def _open_results(root: Path, flags: int) -> int:
    """A file descriptor of ``root/results.jsonl``, never through a symbolic link."""
    path = root / RESULTS
    try:
        return os.open(path, flags | getattr(os, "O_NOFOLLOW", 0), 0o666)
    except OSError:
        if path.is_symlink():
            raise StoreError(f"{path} is a symbolic link; a results folder holds its own "
                             f"{RESULTS}: copy the run instead of linking its files") from None
        raise


def lock_folder(root: Path) -> Any:
    """An exclusive lock on ``root/.lock`` (an open file: closing it releases the lock,
    as does the process's end), holding this process's pid and command; a
    :class:`StoreError` naming the other process if one holds it."""
    fh = open(root / ".lock", "a+", encoding="utf-8")
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on POSIX: no protection
        return fh
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.seek(0)
        holder = shorten(fh.read(300).strip()) or "a process"
        fh.close()
        raise StoreError(f"{root} is being written by another process (pid {holder}); wait "
                         "for it to finish or choose another --out") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"{os.getpid()}: {shlex.join(['riskmpc', *sys.argv[1:]])[:200]}\n")
    fh.flush()
    return fh



def _refuse_links_out(root: Path) -> None:
    """Refuse a writer a trajectory folder that is a link out of ``root``."""
    folders = [root / TRAJECTORIES]
    folders += [p for p in folders[0].iterdir()] if folders[0].is_dir() else []
    for folder in folders:
        if not folder.resolve().is_relative_to(root.resolve()):
            raise StoreError(f"{folder} leads out of the results folder {root} (a symbolic "
                             "link); copy the run instead of linking its files")


def _remove_stale(root: Path) -> None:
    """Delete the temporary files a killed writer left (the caller holds the lock)."""
    for pattern in _STALE:
        for path in root.glob(pattern):
            if path.is_file() and not path.is_symlink():
                path.unlink()


def _lines(path: Path, config: dict[str, Any]
           ) -> Iterator[tuple[int, Any, str | None]]:
    """``(line number, parsed record, problem or None)`` for each complete line of
    ``path``, read one at a time; an unterminated last line is not yielded, nor
    anything for a missing file."""
    if not os.path.lexists(path):
        return
    fd = _open_results(path.parent, os.O_RDONLY)
    with open(fd, "rb") as fh:
        for number, line in enumerate(fh, start=1):
            if not line.endswith(b"\n") or not line.strip():
                continue
            try:
                rec = loads_json(line)
            except (UnicodeDecodeError, json.JSONDecodeError, NestingError) as exc:
                yield number, None, f"not valid JSON ({exc})"
                continue
            yield number, rec, check_record(rec, config)


def _tail(path: Path) -> int:
    """The length of an unterminated last line of ``path`` (0 if it ends with a newline)."""
    fd = _open_results(path.parent, os.O_RDONLY)
    with open(fd, "rb") as fh:
        size = fh.seek(0, os.SEEK_END)
        block = 0
        while block < size:
            block = min(size, block + 65536)
            fh.seek(size - block)
            newline = fh.read(block).rfind(b"\n")
            if newline >= 0:
                return block - newline - 1
        return size


def _scan(root: Path, config: dict[str, Any], writer: bool
          ) -> tuple[set[tuple[str, int]], set[tuple[str, int]], list[str]]:
    """Check ``root/results.jsonl`` (see :meth:`ResultsStore.open`): its keys, its
    failed keys and the notes."""
    path = root / RESULTS
    notes: list[str] = []
    if not os.path.lexists(path):  # killed between config.json and results.jsonl
        return set(), set(), notes
    tail = _tail(path)
    if tail and not writer:
        notes.append(f"{path.name}: skipped an incomplete last line ({tail} bytes: an "
                     "episode being written, or cut off when a run stopped)")
    elif tail:
        notes.append(f"{path.name}: dropped a truncated last line ({tail} bytes, an "
                     "episode in flight when the run stopped); it will run again on --resume")
        fd = _open_results(root, os.O_RDWR)
        with open(fd, "r+b") as fh:
            fh.truncate(fh.seek(0, os.SEEK_END) - tail)
            fh.flush()
            os.fsync(fh.fileno())
    probe = ResultsStore(root, config, set(), set(), [])  # reads trajectories
    keys: set[tuple[str, int]] = set()
    failed: set[tuple[str, int]] = set()
    damaged: list[int] = []
    duplicates = skipped = 0
    for number, rec, problem in _lines(path, config):
        if problem is not None:
            if writer:
                raise StoreError(f"{path}: line {number} is {_problem(problem)}; the file was "
                                 "edited or damaged: remove that line and resume") from None
            notes.append(f"{path.name}: line {number} skipped: {problem}")
            skipped += 1
            continue
        key = (rec["agent"], rec["episode"])
        if key in keys:
            duplicates += 1
            continue
        if writer and rec["status"] == "ok":
            try:
                probe.check_trajectory(rec)
            except TrajectoryError as exc:
                notes.append(f"{rec['agent']} episode {rec['episode']}: its trajectory does "
                             f"not open ({exc}); it runs again")
                damaged.append(number)
                continue
        keys.add(key)
        if rec["status"] != "ok":
            failed.add(key)
    if duplicates:
        notes.append(f"{path.name}: {duplicates} duplicate record(s) ignored")
    if damaged:
        _drop_lines(path, set(damaged))
    return keys, failed, notes


def _problem(problem: str) -> str:
    return problem if problem.startswith("not ") else f"not a record of this run: {problem}"


def _drop_lines(path: Path, numbers: set[int]) -> None:
    """Rewrite ``path`` without the lines ``numbers`` (1-based), atomically."""
    with tempfile.NamedTemporaryFile("wb", dir=path.parent, prefix=f".{path.name}.",
                                     delete=False) as tmp:
        with open(_open_results(path.parent, os.O_RDONLY), "rb") as fh:
            for number, line in enumerate(fh, start=1):
                if number not in numbers:
                    tmp.write(line)
        _finish_temporary(tmp, path)


def _save_npz(path: Path, trajectory: Trajectory) -> None:
    if not path.parent.is_dir():
        path.parent.mkdir(parents=True, exist_ok=True)
        _fsync_folder(path.parent.parent)
    buffer = io.BytesIO()  # in memory first: one write instead of many small seeks
    np.savez(buffer, **trajectory.to_arrays())  # type: ignore[arg-type]  # stub: allow_pickle=?
    with tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz",
                                     delete=False) as tmp:
        tmp.write(buffer.getbuffer())
        _finish_temporary(tmp, path)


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
