"""Where a run's numbers come from: ``provenance.json`` in the results folder.

One entry per writing session (the first run and each ``--resume``), recorded by the
:class:`~riskmpc.evaluation.results.store.ResultsStore` writer when it opens the folder and
completed when it closes it::

    {"sessions": [{"start": "2025-01-01T12:00:00+00:00", "end": ..., "wall_time_s": 31.2,
                   "versions": {"riskmpc": ..., "python": ..., "numpy": ..., ...},
                   "git": {"commit": "58279e9...", "dirty": false} | null,
                   "cpu": {"model": ..., "cores": 2}, "platform": ...,
                   "agent_configs": {agent: {every Config key: value}},
                   "agent_sources": {agent: {"module": ..., "files": n, "sha256": ...,
                                             "distribution": "name version" | null}}}]}

``git`` is the code's commit (:func:`code_state`): the checkout riskmpc runs from (an
editable install), else the commit it was built from (an installed wheel; ``"source":
"build"``: the short hash that setuptools-scm put into the version, see
:func:`build_state`), else null (built without git: the version is then ``0.0``).

A variant (``[agent.NAME] agent = "risk-averse"``) is recorded under its own name with
``"agent"``: the agent it configures, then its resolved config. ``agent_sources`` names the
code each agent runs (:func:`agent_source`): the hash of every ``.py`` file of the
top-level package its class comes from (riskmpc's agents and envs for a built-in agent, the
plug-in's package or module file otherwise), so that ``--resume`` can refuse a run whose agent code
changed, even within one commit or version.

A session without ``end`` was stopped before it closed the folder. Last digits of the
results may differ across machines and library versions: this is how a reader can tell.
Nothing here raises: what cannot be found is recorded as null or as an error string.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
from collections.abc import Mapping
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

PROVENANCE = "provenance.json"
LIBRARIES = ("riskmpc", "numpy", "scipy", "numba", "gymnasium", "matplotlib", "torch",
             "stable-baselines3")
_GIT_TIMEOUT = 2.0  # s


def now() -> str:
    """The current UTC time, ISO 8601 to the second."""
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def versions() -> dict[str, str | None]:
    """Python's and the :data:`LIBRARIES`' installed versions (None: not installed)."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_state() -> dict[str, Any] | None:
    """``{"commit", "dirty"}`` of the git checkout riskmpc runs from, or None (an
    installed wheel, no git, or git too slow)."""
    source = Path(__file__).resolve().parents[2]  # the repository root of an editable install

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(source), *args], capture_output=True,
                              text=True, timeout=_GIT_TIMEOUT, check=True).stdout.strip()

    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != source:
            return None  # riskmpc sits inside some other repository (e.g. a venv in a repo)
        return {"commit": git("rev-parse", "HEAD"),
                "dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}
    except (OSError, subprocess.SubprocessError, ValueError):
        return None


#: setuptools-scm's ``node-and-date`` local version: ``+gHASH``, then ``.dYYYYMMDD`` only when
#: the tree had uncommitted changes at build time
_BUILT_FROM = re.compile(r"\+g(?P<commit>[0-9a-f]{7,40})(?P<dirty>\.d\d{8})?$")


def build_state(version: str | None = None) -> dict[str, Any] | None:
    """``{"commit", "dirty", "source": "build"}`` of the commit riskmpc was built from, read
    off its version (``0.1.devN+gHASH[.dYYYYMMDD]``, setuptools-scm at build time;
    ``version`` defaults to the installed one), or None (built without git: ``0.0``)."""
    if version is None:
        try:
            version = metadata.version("riskmpc")
        except metadata.PackageNotFoundError:
            return None
    match = _BUILT_FROM.search(version)
    if match is None:
        return None
    return {"commit": match["commit"], "dirty": match["dirty"] is not None, "source": "build"}


def code_state() -> dict[str, Any] | None:
    """The commit of the running code: :func:`git_state` (a checkout), else
    :func:`build_state` (an installed build), else None (unknown)."""
    return git_state() or build_state()


def cpu() -> dict[str, Any]:
    """The CPU model (``/proc/cpuinfo`` on Linux, else :func:`platform.processor`) and
    the number of logical cores."""
    model = None
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.lower().startswith(("model name", "hardware", "cpu model")):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"model": model or platform.processor() or platform.machine() or None,
            "cores": os.cpu_count()}


def resolved_agent_config(name: str, overrides: dict[str, Any], model: Any) -> dict[str, Any]:
    """Every key agent ``name`` takes (the fields of its ``Config`` dataclass) with
    ``overrides`` applied, defaults included (``params`` of an agent that is given the
    true theta reads "the episode's true theta"); an agent without a ``Config`` dataclass gives its overrides
    and a note; a failure gives ``{"error": ...}``."""
    from riskmpc.agents.base import build_config
    from riskmpc.agents.registry import agent_traits, load_agent_class
    from riskmpc.evaluation.config.agent_builder import agent_kwargs, stand_in_theta

    try:
        cls = load_agent_class(name)
        config_cls: type | None = getattr(cls, "Config", None)
        if config_cls is None or not dataclasses.is_dataclass(config_cls):
            return {**overrides, "note": "no Config dataclass: only the run's overrides"}
        oracle = agent_traits(cls).requires_true_params
        kwargs = agent_kwargs(cls, overrides, stand_in_theta(model))
        config = build_config(config_cls, name, kwargs)
        resolved = {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.init}
        if oracle:
            resolved["params"] = "the episode's true theta"
        return _jsonable(resolved)
    except Exception as exc:  # provenance never stops a run
        return {"error": f"{type(exc).__name__}: {exc}"}


#: the code a built-in agent runs: riskmpc's top-level modules (jit, trig) and these packages
AGENT_CODE = ("riskmpc.agents", "riskmpc.envs")


@functools.cache
def _files_hash(files: tuple[Path, ...]) -> str:
    """sha256 over ``files`` (sorted absolute paths): each file's name and content."""
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def _code_files(top: str) -> tuple[Path, ...]:
    """The ``.py`` files of the top-level package or module ``top`` (for riskmpc: its own
    modules and the :data:`AGENT_CODE` packages, wherever an editable install keeps them)."""
    import importlib

    origin = getattr(sys.modules.get(top), "__file__", None)
    if origin is None:
        return ()
    path = Path(origin).resolve()
    if path.name != "__init__.py":
        return (path,)
    if top != "riskmpc":
        return tuple(sorted(path.parent.rglob("*.py")))
    files = set(path.parent.glob("*.py"))
    for name in AGENT_CODE:
        files.update(Path(importlib.import_module(name).__file__ or "").resolve().parent
                     .rglob("*.py"))
    return tuple(sorted(files))


@functools.cache
def _distributions() -> Mapping[str, list[str]]:
    """``importlib.metadata.packages_distributions()``, read once per process (it reads the
    metadata of every installed distribution: about 0.4 s, and a sweep asks per cell)."""
    return metadata.packages_distributions()


def agent_source(cls: type) -> dict[str, Any]:
    """The code agent class ``cls`` runs: its module, the count and sha256 of the ``.py``
    files of its top-level package (:func:`_code_files`), and the distribution that
    installed it ("name version", or None)."""
    top = cls.__module__.split(".")[0]
    files = _code_files(top)
    dists = _distributions().get(top) or []
    dist = None
    if dists:
        try:
            dist = f"{dists[0]} {metadata.version(dists[0])}"
        except metadata.PackageNotFoundError:
            dist = None
    return {"module": cls.__module__, "files": len(files),
            "sha256": _files_hash(files) if files else None, "distribution": dist}


def agent_sources(config: dict[str, Any]) -> dict[str, Any]:
    """:func:`agent_source` of every agent of the run ``config`` (a variant: of the agent
    it configures); an agent that cannot be loaded gives ``{"error": ...}``."""
    from riskmpc.agents.registry import load_agent_class

    variants = config.get("variants", {})
    out: dict[str, Any] = {}
    for a in config.get("agents", []):
        try:
            out[a] = agent_source(load_agent_class(variants.get(a, a)))
        except Exception as exc:  # provenance never stops a run
            out[a] = {"error": f"{type(exc).__name__}: {exc}"}
    return out


def session(config: dict[str, Any]) -> dict[str, Any]:
    """A new session entry for the run ``config`` (the store's ``config.json``)."""
    try:
        from riskmpc.evaluation.config.presets import EnvSpec

        model = EnvSpec(**config["env"]).model()
        variants = config.get("variants", {})
        agent_configs: dict[str, Any] = {}
        for a in config["agents"]:
            resolved = resolved_agent_config(variants.get(a, a),
                                             config.get("agent_configs", {}).get(a, {}), model)
            agent_configs[a] = {"agent": variants[a], **resolved} if a in variants else resolved
    except Exception as exc:  # a config without agents/env (tests of the store alone)
        agent_configs = {"error": f"{type(exc).__name__}: {exc}"}
    return {"start": now(), "end": None, "wall_time_s": None, "versions": versions(),
            "git": code_state(), "cpu": cpu(), "platform": platform.platform(),
            "agent_configs": agent_configs, "agent_sources": agent_sources(config)}


def read(root: Path) -> list[dict[str, Any]]:
    """The sessions recorded in ``root`` (empty for a run made before provenance)."""
    try:
        return list(json.loads((Path(root) / PROVENANCE).read_text(encoding="utf-8"))
                    ["sessions"])
    except (OSError, ValueError, KeyError, TypeError, RecursionError):  # deep nesting too
        return []


class SessionRecorder:
    """Appends a session to ``root/provenance.json`` now; :meth:`finish` sets its end."""

    def __init__(self, root: Path, config: dict[str, Any], write: Any) -> None:
        self._root, self._write = Path(root), write
        self._start = time.monotonic()
        self._sessions = read(root) + [session(config)]
        self._save()

    def finish(self) -> None:
        """Record the end time and the wall time [s] of the session."""
        last = self._sessions[-1]
        last["end"] = now()
        last["wall_time_s"] = round(time.monotonic() - self._start, 3)
        self._save()

    def _save(self) -> None:
        self._write(self._root / PROVENANCE,
                    json.dumps({"sessions": self._sessions}, indent=2, sort_keys=True) + "\n")


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)  # "inf", "nan": strict JSON has no such numbers
    if isinstance(value, (bool, int, float, str)) or value is None:
        return value
    if hasattr(value, "tolist"):
        return value.tolist()
    return repr(value)
