"""Agents by name, through the ``riskmpc.agents`` entry-point group.

Our built-ins are registered in ``pyproject.toml`` exactly as a plug-in would be; a
third-party package adds an agent with one entry point::

    [project.entry-points."riskmpc.agents"]
    my-agent = "my_package.module:MyAgent"

The object behind the entry point is called as ``obj(model, **config)``. A plug-in fails
alone, whatever it raises, ``SystemExit`` and any other ``BaseException`` too (see
:func:`is_interrupt`).

An unpackaged class is named by its import path instead, ``"my_module:MyAgent"`` (any
name with a colon, see :func:`is_import_path`): its module must be importable from the
working directory or ``PYTHONPATH``, and the object must be a class with the
:class:`~riskmpc.agents.base.Agent` protocol's methods (``reset``, ``act``,
``diagnostics``), checked before anything of it is called (``"os:system"`` is refused).
"""

from __future__ import annotations

import functools
import json
import multiprocessing
import os
import pickle
import re
import secrets
import signal
import subprocess
import sys
from dataclasses import dataclass
from importlib import metadata
from typing import Any

from riskmpc.agents.config import config_fields
from riskmpc.agents.diagnostics import AgentTraits
from riskmpc.envs.model import CartPoleModel

GROUP = "riskmpc.agents"


class UnknownAgentError(ValueError):
    """No installed agent has this name."""


class AgentLoadError(ImportError):
    """An agent's entry point could not be imported (a broken plug-in); :attr:`reason` is
    what went wrong, without the agent's name (``"SystemExit: ..."``)."""

    def __init__(self, message: str, reason: str | None = None) -> None:
        super().__init__(message)
        self.reason = message if reason is None else reason


class DuplicateAgentError(ValueError):
    """Two installed distributions register an agent under one name."""


class MissingExtraError(ImportError):
    """An optional dependency is not installed; the message names the extra that brings it
    and the command that installs it (see :func:`install_command`)."""


def install_command(extra: str, distribution: str = "riskmpc") -> str:
    """``pip install "riskmpc[extra]"``: how to install ``distribution``'s ``extra``."""
    return f'pip install "{distribution}[{extra}]"'


@dataclass(frozen=True)
class AgentSpec:
    """One registered agent: its name, ``module:attr`` target, the distribution it comes
    from and the extras of that distribution it needs to run (the entry point's
    ``[extra, ...]`` suffix, e.g. ``"riskmpc.agents.mpc.peer_casadi:RiskAverseIpoptMPC [bench]"``)."""

    name: str
    target: str
    distribution: str
    version: str
    extras: tuple[str, ...] = ()


def is_interrupt(exc: BaseException) -> bool:
    """Whether ``exc``, raised by plug-in code, must stop the caller rather than fail the
    plug-in: only a ``KeyboardInterrupt`` in the main process that a signal raised (Ctrl-C).
    In a worker process (which ignores Ctrl-C) it is the plug-in's own failure, like
    ``SystemExit``; so it is in the main process when a SIGINT handler of riskmpc's command
    line is in place (its signals raise ``KeyboardInterrupt`` subclasses with a ``signum``,
    :mod:`riskmpc.evaluation.run.interrupts`): a plain ``KeyboardInterrupt`` is then the
    plug-in's own. Under Python's default handler the two cannot be told apart, and any
    ``KeyboardInterrupt`` stops the caller."""
    if not isinstance(exc, KeyboardInterrupt) or multiprocessing.parent_process() is not None:
        return False
    return (hasattr(exc, "signum")
            or signal.getsignal(signal.SIGINT) in (signal.default_int_handler, None))


def _specs() -> list[AgentSpec]:
    """Every registered spec, sorted. Reading the entry points of every installed
    distribution is a scan of every distribution's metadata, and one ``riskmpc evaluate``
    asks many times (docs/performance.md), so the answer is kept for as long as no folder
    on ``sys.path`` changes (a ``pip install`` or a new path entry is seen at the next
    call; an ``entry_points.txt`` edited in place is not)."""
    key = tuple((entry, _mtime_ns(entry)) for entry in sys.path)
    return list(_specs_on(key))


def _mtime_ns(path: str) -> int | None:
    try:
        return os.stat(path or ".").st_mtime_ns
    except OSError:
        return None


@functools.lru_cache(maxsize=4)
def _specs_on(path_state: tuple[tuple[str, int | None], ...]) -> tuple[AgentSpec, ...]:
    """The specs of the distributions found on ``sys.path`` in the state ``path_state``
    (its entries and their modification times: the cache key of :func:`_specs`)."""
    seen: dict[tuple[str, str, str], AgentSpec] = {}
    for dist in metadata.distributions():
        # entry_points.txt first: METADATA is parsed only for distributions with our group
        eps = [ep for ep in dist.entry_points if ep.group == GROUP]
        if not eps:
            continue
        dist_name, version = dist.metadata["Name"] or "?", dist.version or "?"
        for ep in eps:
            spec = AgentSpec(ep.name, f"{ep.module}:{ep.attr}" if ep.attr else ep.module,
                             dist_name, version, tuple(ep.extras))
            seen.setdefault((spec.name, spec.target, spec.distribution), spec)
    return tuple(sorted(seen.values(), key=lambda s: (s.name, s.distribution)))


def list_agents() -> dict[str, list[AgentSpec]]:
    """Installed agents by name. A name with more than one spec is a conflict (see
    :func:`duplicate_agents`); nothing is imported."""
    out: dict[str, list[AgentSpec]] = {}
    for spec in _specs():
        out.setdefault(spec.name, []).append(spec)
    return out


def duplicate_agents() -> dict[str, list[AgentSpec]]:
    """Names registered by more than one distribution (or twice with different targets)."""
    return {name: specs for name, specs in list_agents().items() if len(specs) > 1}


def get_agent_spec(name: str) -> AgentSpec:
    """The one spec registered as ``name``; raises if unknown or registered twice."""
    agents = list_agents()
    if name not in agents:
        raise UnknownAgentError(f"unknown agent {name!r}; installed agents: {sorted(agents)}")
    specs = agents[name]
    if len(specs) > 1:
        where = ", ".join(f"{s.target} from {s.distribution}" for s in specs)
        raise DuplicateAgentError(f"agent name {name!r} is registered more than once ({where}); "
                                  "uninstall one of the distributions")
    return specs[0]


def missing_extras(spec: AgentSpec) -> list[str]:
    """The extras of ``spec`` (see :class:`AgentSpec`) with a requirement that is not
    installed: the agent imports, but running it would fail on that import. Read off the
    distribution's own metadata (``pyproject.toml``'s optional dependencies)."""
    try:
        requires = metadata.requires(spec.distribution) or []
    except metadata.PackageNotFoundError:
        return []
    missing = []
    for extra in spec.extras:
        names = [_requirement_name(r) for r in requires if _marker_extra(r) == _normalise(extra)]
        if any(n != _normalise(spec.distribution) and not _installed(n) for n in names):
            missing.append(extra)
    return missing


def _normalise(name: str) -> str:
    """A distribution name in its normal form (PEP 503: lower case, runs of ``-_.`` as ``-``)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirement_name(requirement: str) -> str:
    match = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement)
    return _normalise(match.group(1)) if match else ""


def _marker_extra(requirement: str) -> str | None:
    """The extra of a ``Requires-Dist`` line (``...; extra == "bench"``), None if it has none."""
    match = re.search(r"""extra\s*==\s*["']([^"']+)["']""", requirement.partition(";")[2])
    return _normalise(match.group(1)) if match else None


def _installed(distribution: str) -> bool:
    try:
        metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return False
    return True


def is_import_path(name: str) -> bool:
    """Whether agent ``name`` is an import path ``"module:attr"`` rather than a registered
    name (entry-point names never hold a colon here)."""
    module, sep, attr = name.partition(":")
    return bool(sep and module and attr)


def load_agent_class(name: str) -> Any:
    """Import the object registered as ``name``, or at the import path ``"module:attr"``
    (a class or factory ``(model, **config)``; the working directory is searched too)."""
    if is_import_path(name):
        if os.getcwd() not in sys.path:  # a console script's path starts at its bin folder
            sys.path.append(os.getcwd())
        return _check_agent_class(
            _import(name, f"agent {name!r} (from the working directory or PYTHONPATH)"), name)
    spec = get_agent_spec(name)
    return _import(spec.target, f"agent {name!r} ({spec.target} from {spec.distribution})")


#: The methods of the Agent protocol a ``module:Class`` target must have.
PROTOCOL_METHODS = ("reset", "act", "diagnostics")


def _check_agent_class(obj: Any, name: str) -> Any:
    """``obj`` if it is a class with the agent protocol's methods; else an
    :class:`AgentLoadError` naming ``name`` (nothing of ``obj`` is called)."""
    if not isinstance(obj, type):
        raise AgentLoadError(f"agent {name!r} is a {type(obj).__name__}, not a class: a "
                             "module:Class agent must be a class with the methods "
                             f"{', '.join(PROTOCOL_METHODS)} (see riskmpc.agents.base.Agent)")
    missing = [m for m in PROTOCOL_METHODS if not callable(getattr(obj, m, None))]
    if missing:
        raise AgentLoadError(f"agent {name!r} is a class without the agent protocol's "
                             f"method(s) {', '.join(missing)} (see riskmpc.agents.base.Agent)")
    return obj


def _import(target: str, what: str) -> Any:
    """The object at ``target = "module:attr"``; any failure is an :class:`AgentLoadError`
    naming ``what``. A plug-in's module is imported in a probe process first
    (:func:`probe`), so an import that ends its process, hangs or raises costs only
    this agent."""
    module, _, attr = target.partition(":")
    if needs_probe(target) and module not in sys.modules:
        failure = probe(_IMPORT_PROBE, (target,), f"importing {target}")
        if failure is not None:
            raise AgentLoadError(f"{what} failed to load: {failure}", failure)
    try:
        obj: Any = __import__(module, fromlist=["_"])
        for part in attr.split(".") if attr else ():
            obj = getattr(obj, part)
    except BaseException as exc:  # a broken plug-in must fail alone, with its name
        if is_interrupt(exc):
            raise
        reason = f"{type(exc).__name__}: {exc}"
        raise AgentLoadError(f"{what} failed to load: {reason}", reason) from exc
    return obj


#: How long a plug-in's probe process (:func:`probe`) may take [s]: importing the
#: plug-in, or building it once.
PROBE_TIMEOUT = 300.0
#: Set in a probe process: the plug-in is imported there directly, not probed again.
PROBE_VARIABLE = "RISKMPC_AGENT_PROBE"

#: A probe's code, run by :func:`probe`: import ``module:attr`` (Python's standard
#: library only, so a small plug-in's probe costs its own import).
_IMPORT_PROBE = """
module, _, attr = ARGS[0].partition(":")
obj = __import__(module, fromlist=["_"])
for part in attr.split(".") if attr else ():
    obj = getattr(obj, part)
"""

#: The probe process: on the parent's import path (argv[2], JSON: a folder a program or a
#: test put on ``sys.path`` holds a ``module:Class`` as much as ``PYTHONPATH`` does), runs
#: ``CODE`` (argv[3]) with ``ARGS`` (argv[4:]) and ``STDIN`` (its input's bytes), then
#: writes ``<token> ok`` or ``<token> failed <reason>`` on its own copy of stdout; the
#: plug-in's prints go to stderr, which the parent drops.
_PROBE_MAIN = r"""
import json, os, sys
token = sys.argv[1]
sys.path[:] = json.loads(sys.argv[2])
report = os.fdopen(os.dup(1), "w")
os.dup2(2, 1)
try:
    exec(compile(sys.argv[3], "<riskmpc probe>", "exec"),
         {"ARGS": sys.argv[4:], "STDIN": sys.stdin.buffer.read()})
except BaseException as exc:
    text = " ".join(f"{type(exc).__name__}: {exc}"[:100_000].split()).rstrip(":")  # one line
    report.write(f"{token} failed {text}\n")
else:
    report.write(f"{token} ok\n")
report.flush()
"""


def is_builtin(target: str) -> bool:
    """Whether ``target`` (``module:attr``) is one of riskmpc's own agents (a plug-in's
    otherwise, a ``module:Class`` included)."""
    module = target.partition(":")[0]
    return module == "riskmpc" or module.startswith("riskmpc.")


def needs_probe(target: str) -> bool:
    """Whether ``target`` (``module:attr``) is to be tried in a probe process before this
    process imports or builds it: a plug-in's (not :func:`is_builtin`), when this is the
    main process (a worker's failure costs only that worker) and not a probe itself."""
    return (not is_builtin(target) and multiprocessing.parent_process() is None
            and PROBE_VARIABLE not in os.environ)


def probe(code: str, args: tuple[str, ...], what: str, payload: Any = None) -> str | None:
    """Run ``code`` in a fresh Python process (this one's interpreter, working folder,
    environment and ``sys.path``) and say how it failed: None if it finished, else its reason, one line,
    e.g. ``"SystemExit: bye"``, ``"the process ended (exit code 3) while importing m:A"``
    or ``"importing m:A did not finish in 300 s"`` (``what`` says what the code does).
    ``code`` sees ``ARGS`` (``args``) and ``STDIN`` (``payload`` pickled). What ends the
    probe (``os._exit``, a crash, a hang, a ``KeyboardInterrupt``) ends only the probe;
    Ctrl-C here stops the probe and raises."""
    token = secrets.token_hex(8)
    stdin = pickle.dumps(payload)
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE_MAIN, token, json.dumps(sys.path),
                               code, *args], input=stdin,
                              capture_output=True, timeout=PROBE_TIMEOUT,
                              env={**os.environ, PROBE_VARIABLE: "1"})
    except subprocess.TimeoutExpired:
        return f"{what} did not finish in {PROBE_TIMEOUT:.0f} s"
    for line in done.stdout.decode(errors="replace").splitlines():
        if line == f"{token} ok":
            return None
        if line.startswith(f"{token} failed "):
            return line[len(token) + 8:]
    ended = (f"signal {-done.returncode}" if done.returncode < 0
             else f"exit code {done.returncode}")
    return f"the process ended ({ended}) while {what}"


def agent_target(name: str) -> str:
    """The ``module:attr`` behind agent ``name`` (itself for an import path)."""
    return name if is_import_path(name) else get_agent_spec(name).target



def config_keys(agent: Any) -> set[str] | None:
    """The config keys an agent class (or instance) takes: the fields of its ``Config``
    dataclass; None for a plug-in without one (or for None). The one place the harness
    asks which keys an agent takes."""
    return config_fields(getattr(agent, "Config", None))


def agent_traits(agent: Any) -> AgentTraits:
    """The :class:`~riskmpc.agents.diagnostics.AgentTraits` of an agent class (or
    instance): its ``traits`` attribute, or the plain ``AgentTraits()`` for a minimal
    plug-in without one. The one place the harness reads them.

    Raises:
        TypeError: ``traits`` is there but is not an ``AgentTraits``.
    """
    traits = getattr(agent, "traits", None)
    if traits is None:
        return AgentTraits()
    if not isinstance(traits, AgentTraits):
        name = getattr(agent, "__name__", type(agent).__name__)
        raise TypeError(f"{name}.traits must be a riskmpc.agents.diagnostics.AgentTraits, "
                        f"got {traits!r}")
    return traits


def make_agent(name: str, model: CartPoleModel, **config: Any) -> Any:
    """Build the agent registered as ``name`` from the public ``model`` and its ``config``.

    Raises:
        UnknownAgentError: no such agent (the message lists the installed ones).
        AgentLoadError: the agent's module failed to import.
        ConfigError: an unknown config key (the message lists the allowed ones) or bad value.
    """
    return load_agent_class(name)(model, **config)
