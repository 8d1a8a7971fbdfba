"""The agents of a preset: ``agents = [...]``, ``[agent.NAME]`` tables, variants,
``module:Class`` names and the shared ``[agents-common]`` table.

- **Names.** ``agents`` is ``"all"`` (every installed agent but the benchmark peers, then
  every variant the preset defines) or a list of names: installed agents, variants of this
  preset, or import paths ``"my_module:MyAgent"`` (an unpackaged class, importable from the
  working directory or ``PYTHONPATH``).
- **Variants.** A table with an ``agent`` key configures another agent under its own
  name, so several configurations of one agent run side by side::

      [agent.ra-99]
      agent = "risk-averse"   # the registered agent (or module:Class) it configures
      level = 0.99

  A variant's name is not an installed agent's, and it configures a real agent (not
  another variant).
- **[agents-common]** holds keys shared by every agent of the run. Each selected agent
  takes the common keys its ``Config`` has; its own
  ``[agent.NAME]`` table overrides them. An agent without a ``Config`` dataclass takes
  none. A common key that no installed agent takes is an error (a typo); one that only
  unselected agents take is unused, silently (``--agents random`` on a preset whose
  common table configures the MPC family).
- **Checks.** Every ``[agent.NAME]`` table is checked, whether the run selects the agent
  or not: a key the agent does not use and a NAME one typo away from an installed agent
  are errors; a table for an agent that is not installed (an absent plug-in) is only a
  warning. Values are checked when the agents are built
  (:func:`riskmpc.evaluation.config.agent_builder.check_agents`).
- **Budget of one step.** An agent's ``horizon x n_scenarios`` (the plan's scenario steps)
  and ``horizon x n_scenarios x n_particles`` are bounded (:data:`STEP_BUDGET`, a key the
  agent lacks or ignores counts as 1), so one step fits in memory and time; each key alone
  is bounded by the agent's own ``Config``.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from riskmpc.agents.base import ConfigError
from riskmpc.agents.registry import (
    AgentLoadError,
    DuplicateAgentError,
    agent_traits,
    config_keys,
    is_import_path,
    load_agent_class,
)

VARIANT_KEY = "agent"
#: Keys whose product bounds the work of one step -> its largest value.
STEP_BUDGET = {("horizon", "n_scenarios"): 100_000,
               ("horizon", "n_scenarios", "n_particles"): 1_000_000_000}


@dataclass(frozen=True)
class AgentSelection:
    """The resolved agents of a run.

    Attributes:
        names: the run's agent names, in the preset's order.
        variants: variant name -> the agent it configures (only the selected variants).
        configs: agent name -> its keyword config (common keys merged, ``agent`` removed).
        warnings: what the checks noticed but did not refuse.
    """

    names: tuple[str, ...]
    variants: dict[str, str]
    configs: dict[str, dict[str, Any]]
    warnings: tuple[str, ...]


def select_agents(value: Any, tables: dict[str, dict[str, Any]], common: dict[str, Any],
                  installed: list[str], error: Callable[[str], Exception]) -> AgentSelection:
    """Resolve ``agents = value`` with the ``[agent.*]`` ``tables`` and the
    ``[agents-common]`` table ``common`` (see the module docstring); invalid input raises
    ``error(message)``."""
    variants = _variants(tables, installed, error)
    warnings = _check_tables(tables, installed, variants, error)
    names = _names(value, installed, variants, error)
    configs: dict[str, dict[str, Any]] = {}
    taken: set[str] = set()
    for name in names:
        keys = config_keys(_class_or_none(variants.get(name, name)))
        shared = {k: v for k, v in common.items() if keys is not None and k in keys}
        taken |= set(shared)
        own = {k: v for k, v in tables.get(name, {}).items() if k != VARIANT_KEY}
        if shared or own:
            configs[name] = {**shared, **own}
    unused = sorted(set(common) - taken)
    if unused:
        others = set().union(*(config_keys(_class_or_none(a)) or set() for a in installed))
        unknown = [k for k in unused if k not in others]
        if unknown:
            raise error(f"[agents-common]: key(s) {unknown} fit no installed agent's config "
                        "(see `help(riskmpc.agents.mpc.agent.MPCAgent.Config)`)")
    for name in names:
        _check_step_budget(name, _class_or_none(variants.get(name, name)),
                           configs.get(name, {}), error)
    return AgentSelection(tuple(names), {n: variants[n] for n in names if n in variants},
                          configs, tuple(warnings))


def _check_step_budget(name: str, cls: Any, config: dict[str, Any],
                       error: Callable[[str], Exception]) -> None:
    """Refuse a config of agent ``name`` whose one step exceeds :data:`STEP_BUDGET`."""
    config_cls: Any = getattr(cls, "Config", None)
    if not isinstance(config_cls, type) or not dataclasses.is_dataclass(config_cls):
        return
    taken = config_keys(cls) or set()
    try:  # a bad value alone: the agent's Config names it when the agent is built
        settings = config_cls(**{k: v for k, v in config.items() if k in taken})
    except Exception:  # noqa: BLE001 - any refusal of the Config's own checks
        return
    for keys, most in STEP_BUDGET.items():
        values = [getattr(settings, k, 1) if k in taken else 1 for k in keys]
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
            continue
        if math.prod(values) > most:
            shown = " x ".join(f"{k} {v}" for k, v in zip(keys, values, strict=False))
            raise error(f"[agent.{name}]: {shown} = {math.prod(values):.3g} per step, more "
                        f"than the {most:.3g} one step may take (memory and time); lower "
                        f"{', '.join(keys)}")


def _class_or_none(name: str) -> Any:
    """The class of agent ``name``, or None if it cannot be loaded (it fails alone later)."""
    try:
        return load_agent_class(name)
    except (AgentLoadError, DuplicateAgentError):
        return None


def _load_import_path(name: str, error: Callable[[str], Exception]) -> Any:
    try:
        return load_agent_class(name)
    except AgentLoadError as exc:
        raise error(str(exc)) from None


def _variants(tables: dict[str, dict[str, Any]], installed: list[str],
              error: Callable[[str], Exception]) -> dict[str, str]:
    """variant name -> the agent it configures, for every table with an ``agent`` key."""
    variants = {}
    for name, table in tables.items():
        if VARIANT_KEY not in table:
            continue
        target = table[VARIANT_KEY]
        if not isinstance(target, str):
            raise error(f"[agent.{name}]: 'agent' must be the name of the agent it configures, "
                        f"got {target!r}")
        if name in installed or is_import_path(name):
            raise error(f"[agent.{name}]: a variant (agent = {target!r}) needs a name of its "
                        f"own; {name!r} is an agent already (e.g. [agent.{name}-2])")
        variants[name] = target
    for name, target in variants.items():
        if target in variants:
            raise error(f"[agent.{name}]: agent = {target!r} is itself a variant; name the "
                        f"agent it configures ({variants[target]!r})")
        if target not in installed and not is_import_path(target):
            close = difflib.get_close_matches(target, installed, n=1, cutoff=0.6)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise error(f"[agent.{name}]: agent = {target!r} is not an installed agent{hint} "
                        f"(installed: {installed}; or give module:Class)")
    return variants


def _check_tables(tables: dict[str, dict[str, Any]], installed: list[str],
                  variants: dict[str, str], error: Callable[[str], Exception]) -> list[str]:
    """Check every ``[agent.NAME]`` table's keys, selected or not; returns the warnings."""
    warnings = []
    for name, table in tables.items():
        target = variants.get(name, name)
        if target not in installed and not is_import_path(target):
            close = difflib.get_close_matches(name, installed, n=1, cutoff=0.8)
            if close:
                raise error(f"[agent.{name}]: no agent {name!r}; did you mean "
                            f"[agent.{close[0]}]? (installed: {installed})")
            warnings.append(f"[agent.{name}] ignored: agent {name!r} is not installed "
                            f"(installed: {installed})")
            continue
        if is_import_path(target):
            cls = _load_import_path(target, error)
        else:
            cls = _class_or_none(target)  # a broken plug-in fails alone
        check = getattr(cls, "check_config_keys", None)
        if check is None:
            continue  # no BaseAgent: its config is checked when it is built
        try:
            check([k for k in table if k != VARIANT_KEY])
        except ConfigError as exc:
            raise error(f"[agent.{name}]: {exc}") from None
    return warnings


def _all_agents(installed: list[str]) -> list[str]:
    """Every installed agent but the benchmark peers (``AgentTraits.benchmark_peer``)."""
    selected = []
    for name in installed:
        cls = _class_or_none(name)  # a broken plug-in stays in the run and fails alone
        try:
            peer = cls is not None and agent_traits(cls).benchmark_peer
        except TypeError:  # traits that are no AgentTraits: the plug-in fails when built
            peer = False
        if peer is not True:
            selected.append(name)
    return selected


def _names(value: Any, installed: list[str], variants: dict[str, str],
           error: Callable[[str], Exception]) -> list[str]:
    if value == "all":
        return _all_agents(installed) + list(variants)
    if (not isinstance(value, list) or not value
            or not all(isinstance(v, str) for v in value)):
        raise error(f"'agents' must be \"all\" or a non-empty list of agent names, got "
                    f"{value!r}; installed: {installed}")
    unknown = [v for v in value if v not in installed and v not in variants
               and not is_import_path(v)]
    if unknown:
        defined = f"; variants of this preset: {sorted(variants)}" if variants else ""
        raise error(f"unknown agent(s) {unknown}; installed: {installed}{defined} (see "
                    "`riskmpc agents`; an unpackaged class is named module:Class)")
    if len(set(value)) != len(value):
        raise error(f"'agents' lists an agent twice: {value}")
    for name in value:
        if is_import_path(name):
            _load_import_path(name, error)
    return list(value)
