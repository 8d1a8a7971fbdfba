"""Run configurations: the shipped presets (``paper``, ``default``) and users' TOML files.

A preset is a TOML file; every key is optional. An absent env key takes the paper's plant
(Section 7: theta* = (0.2, 0.5), sigma_w = 0.01, the prior box below); an absent agent key
takes that agent's own ``Config`` default, this project's settings, not the paper's (e.g.
``horizon = 15`` where the paper plans 5 steps; the ``paper`` preset states the paper's)::

    description = "free text"
    episodes = 50                 # Monte Carlo episodes per agent
    seed = 0                      # root seed (see riskmpc.evaluation.config.seeding)
    max_steps = 100               # steps per episode
    agents = "all"                # every installed agent but benchmark peers, or a list of names
    [env]
    params = [0.2, 0.5]           # true theta = (m [kg], l [m]), or "prior" (drawn per episode)
    noise_std = 0.01              # sigma_w
    mass_bounds = [0.05, 0.5]     # prior support of m [kg]
    length_bounds = [0.25, 1.0]   # prior support of l [m]
    initial_state = [0, 0, 0, 0]  # x0 [m, m/s, rad, rad/s]
    force_limit = 10.0            # |u| <= force_limit [N]
    track_limit = 0.6             # |p| <= track_limit [m] (absent: an unbounded track)
    terminate_on_track_limit = false  # end an episode when the cart leaves the track
    param_schedule = [[2.5, [0.4, 0.5]]]  # theta changes: [[time s, [m, l]], ...]
    [agents-common]               # keys shared by every agent that takes them
    horizon = 5
    [agent.risk-averse]           # keyword config of one agent (its Config fields)
    horizon = 5
    [agent.ra-99]                 # a variant: another configuration of an agent, own name
    agent = "risk-averse"
    coverage = 0.99

``agents`` may name installed agents, the preset's variants and unpackaged classes as
``"my_module:MyAgent"``; :mod:`riskmpc.evaluation.config.preset_agents` says how names, variants
and ``[agents-common]`` resolve. Any key can be changed from the command line
(``--set env.noise_std=0.02``, :mod:`riskmpc.evaluation.config.overrides`) before the checks.

Everything is checked before anything runs; errors are :class:`PresetError` with a
message that says what is wrong and what is allowed. Every ``[agent.NAME]`` table is
checked, whether the run selects the agent or not: a key the agent does not use and a
NAME one typo away from an installed agent are errors; a table for an agent that is not
installed (an absent plug-in) is only a warning.
"""

from __future__ import annotations

import math
import sys
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, overload

from riskmpc.agents.registry import list_agents
from riskmpc.envs.model import CartPoleModel, ParamSchedule
from riskmpc.evaluation.config.bounded_text import NestingError, loads_toml, quote
from riskmpc.evaluation.config.overrides import PAPER_THETA, OverrideError, apply_overrides
from riskmpc.evaluation.config.preset_agents import select_agents

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

_TOP_KEYS = {"description", "episodes", "seed", "max_steps", "agents", "env", "agent",
             "agents-common"}
_MODEL = CartPoleModel()  # the model's defaults are the plant's defaults
_ENV_KEYS = {"params", "noise_std", "mass_bounds", "length_bounds", "initial_state",
             "force_limit", "track_limit", "terminate_on_track_limit", "param_schedule"}
#: Largest ``episodes`` and ``max_steps`` a preset may ask for.
MAX_EPISODES, MAX_STEPS = 1_000_000, 100_000
#: Largest theta / prior bound [kg, m], sigma_w and |x0| component a preset may give
#: (every agent was run at these edges).
PLANT_LIMITS = (10.0, 1.0, 10.0)
#: Smallest pole mass [kg] and length [m] (true theta, prior bounds, schedule) and sigma_w:
#: a pole shorter than 1 cm swings faster than RK4 at dt = 0.05 s can follow (the state
#: overflows), and the filter's Gaussian density underflows at a far smaller sigma_w.
PLANT_MINIMA = {"mass": 1e-6, "length": 0.01, "noise_std": 1e-6}
#: Largest force_limit and track_limit [N, m]: beyond them the LQR tail does not converge.
MAX_FORCE, MAX_TRACK = 1e4, 1e4


class PresetError(ValueError):
    """A preset or its overrides are invalid; the message says what is allowed."""


@dataclass(frozen=True)
class EnvSpec:
    """The plant of a run.

    Attributes:
        params: fixed true theta ``(m [kg], l [m])``, or None to draw it from the prior
            per episode.
        noise_std: sigma_w of the process noise.
        mass_bounds, length_bounds: prior support of m [kg] and l [m].
        initial_state: x0 ``(4,)`` [m, m/s, rad, rad/s].
        force_limit: |u| <= force_limit [N].
        track_limit: |p| <= track_limit [m], or None (unbounded).
        terminate_on_track_limit: end an episode when the cart leaves the track.
        param_schedule: ``((time [s], (m, l)), ...)``: hidden theta changes during an
            episode (see the env), or None.
    """

    params: tuple[float, float] | None = PAPER_THETA
    noise_std: float = _MODEL.noise_std
    mass_bounds: tuple[float, float] = _MODEL.mass_bounds
    length_bounds: tuple[float, float] = _MODEL.length_bounds
    initial_state: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    force_limit: float = _MODEL.force_bound
    track_limit: float | None = _MODEL.track_limit
    terminate_on_track_limit: bool = False
    param_schedule: tuple[tuple[float, tuple[float, float]], ...] | None = None

    def model(self) -> CartPoleModel:
        """The public :class:`CartPoleModel` every agent of the run is built from (the
        limits a controller may know; never theta or the schedule)."""
        return CartPoleModel(noise_std=self.noise_std, mass_bounds=self.mass_bounds,
                             length_bounds=self.length_bounds, force_bound=self.force_limit,
                             track_limit=self.track_limit)

    def env_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of the env besides its ``model``."""
        return {"terminate_on_track_limit": self.terminate_on_track_limit,
                "param_schedule": self.param_schedule}


@dataclass(frozen=True)
class RunConfig:
    """A fully resolved run: what to run, how often, on which plant, with which seeds.

    Attributes:
        name: preset name or file stem (names the default output folder).
        episodes: episodes per agent; episode indices are ``0 .. episodes-1``.
        seed: root seed.
        max_steps: steps per episode.
        env: the plant.
        agents: agent names to run, in report order.
        agent_configs: keyword config per agent in ``agents`` (missing = agent defaults).
        variants: run name -> the agent it configures, for the variants in ``agents``
            (``[agent.NAME] agent = ...``); other names are the agent itself.
    """

    name: str
    episodes: int = 50
    seed: int = 0
    max_steps: int = 100
    env: EnvSpec = field(default_factory=EnvSpec)
    agents: tuple[str, ...] = ()
    agent_configs: dict[str, dict[str, Any]] = field(default_factory=dict)
    variants: dict[str, str] = field(default_factory=dict)

    def agent_class(self, agent: str) -> str:
        """The registered name (or ``module:Class``) agent ``agent`` is built from."""
        return self.variants.get(agent, agent)

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form, stored with the results and compared on ``--resume``
        (``variants`` only when there are some, as runs without variants always stored)."""
        out = asdict(self)
        out["env"]["params"] = None if self.env.params is None else list(self.env.params)
        if not self.variants:
            del out["variants"]
        return _jsonable(out)


def preset_names() -> list[str]:
    """Presets shipped with the package."""
    folder = resources.files("riskmpc.evaluation.config") / "presets"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def read_preset(source: str) -> tuple[str, dict[str, Any]]:
    """``(name, raw TOML table)`` of a shipped preset name or a path to a TOML file."""
    path = Path(source)
    if path.is_file():
        try:
            text, name = path.read_text(encoding="utf-8"), path.stem
        except UnicodeDecodeError as exc:
            raise PresetError(f"preset {source!r} is not UTF-8 text ({exc.reason} at byte "
                              f"{exc.start}); save it as UTF-8") from None
    elif source in preset_names():
        text = (resources.files("riskmpc.evaluation.config") / "presets" / f"{source}.toml").read_text(
            encoding="utf-8")
        name = source
    elif source.endswith(".toml"):
        raise PresetError(f"preset file {source!r} does not exist; give a TOML file or one "
                          f"of the presets {preset_names()}")
    else:
        raise PresetError(f"unknown preset {source!r}; give one of {preset_names()} or a path "
                          "to a .toml file")
    try:
        return name, loads_toml(text)
    except tomllib.TOMLDecodeError as exc:
        raise PresetError(f"preset {source!r} is not valid TOML: {exc}") from None
    except NestingError as exc:
        raise PresetError(f"preset {source!r} is {exc}") from None


def load_run_config(source: str = "default", *, agents: list[str] | None = None,
                    episodes: int | None = None, seed: int | None = None,
                    overrides: list[str] | None = None) -> tuple[RunConfig, list[str]]:
    """Resolve a preset (name or file) with command-line overrides (see
    :func:`preset_table`).

    Returns the config and a list of warnings (e.g. a config table for an agent that is
    not installed and not selected). Raises :class:`PresetError` on any invalid input.
    """
    return parse_run_config(*preset_table(source, agents=agents, episodes=episodes, seed=seed,
                                          overrides=overrides))


def preset_table(source: str, *, agents: list[str] | None = None, episodes: int | None = None,
                 seed: int | None = None, overrides: list[str] | None = None
                 ) -> tuple[str, dict[str, Any]]:
    """``(name, raw table)`` of a preset with command-line overrides applied, not yet
    checked: ``overrides`` are ``"KEY=VALUE"`` assignments (``--set``, see
    :mod:`riskmpc.evaluation.config.overrides`), applied before ``agents``, ``episodes`` and
    ``seed``."""
    name, raw = read_preset(source)
    try:
        raw = apply_overrides(raw, overrides or [])
    except OverrideError as exc:
        raise PresetError(str(exc)) from None
    if agents is not None:
        raw["agents"] = agents[0] if agents == ["all"] else list(agents)
    if episodes is not None:
        raw["episodes"] = episodes
    if seed is not None:
        raw["seed"] = seed
    return name, raw


def parse_run_config(name: str, raw: dict[str, Any]) -> tuple[RunConfig, list[str]]:
    """Validate a raw TOML table (see the module docstring) into a :class:`RunConfig`."""
    _check_keys("the preset", raw, _TOP_KEYS)
    if not isinstance(raw.get("description", ""), str):
        raise PresetError("'description' must be a string")
    episodes = _integer(raw, "episodes", 50, minimum=1, maximum=MAX_EPISODES)
    seed = _integer(raw, "seed", 0, minimum=0)
    max_steps = _integer(raw, "max_steps", 100, minimum=1, maximum=MAX_STEPS)
    env = _parse_env(raw.get("env", {}))
    tables = raw.get("agent", {})
    if not isinstance(tables, dict) or not all(isinstance(t, dict) for t in tables.values()):
        raise PresetError("'agent' must hold one table per agent, e.g. [agent.nominal] with "
                          "horizon = 5")
    common = raw.get("agents-common", {})
    if not isinstance(common, dict) or any(isinstance(v, dict) for v in common.values()):
        raise PresetError("'agents-common' must be one table of config keys, e.g. "
                          "[agents-common] with horizon = 5")
    selection = select_agents(raw.get("agents", "all"), tables, common,
                              sorted(list_agents()), PresetError)
    configs = {a: _tuples(c) for a, c in selection.configs.items()}
    return RunConfig(name=name, episodes=episodes, seed=seed, max_steps=max_steps, env=env,
                     agents=selection.names, agent_configs=configs,
                     variants=selection.variants), list(selection.warnings)


# --- helpers -----------------------------------------------------------------------------
def _check_keys(where: str, table: Any, allowed: set[str]) -> None:
    if not isinstance(table, dict):
        raise PresetError(f"{where} must be a table with keys {sorted(allowed)}")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise PresetError(f"unknown key(s) {unknown} in {where}; allowed: {sorted(allowed)}")


def _integer(table: dict[str, Any], key: str, default: int, minimum: int,
             maximum: int | None = None) -> int:
    value = table.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise PresetError(f"{key!r} must be an integer >= {minimum}, got {value!r}")
    if maximum is not None and value > maximum:
        raise PresetError(f"{key!r} must be at most {maximum}, got {value!r}")
    return value


@overload
def _numbers(value: Any, key: str, n: Literal[2]) -> tuple[float, float]: ...


@overload
def _numbers(value: Any, key: str, n: Literal[4]) -> tuple[float, float, float, float]: ...


def _numbers(value: Any, key: str, n: int) -> tuple[float, ...]:
    if (not isinstance(value, (list, tuple)) or len(value) != n
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
            or not all(math.isfinite(v) for v in value)):
        raise PresetError(f"env.{key} must be a list of {n} finite numbers, got {value!r}")
    return tuple(float(v) for v in value)


def _parse_env(table: Any) -> EnvSpec:
    _check_keys("[env]", table, _ENV_KEYS)
    defaults = EnvSpec()
    params = table.get("params", list(PAPER_THETA))
    if params == "prior":
        theta = None
    elif isinstance(params, str):
        raise PresetError(f"env.params must be \"prior\" or [mass, length], got {params!r}")
    else:
        theta = _numbers(params, "params", 2)
        if min(theta) <= 0:
            raise PresetError(f"env.params must be positive [mass kg, length m], got {params!r}")
    noise = table.get("noise_std", defaults.noise_std)
    if isinstance(noise, bool) or not isinstance(noise, (int, float)):
        raise PresetError(f"env.noise_std must be a number >= 0, got {noise!r}")
    spec = EnvSpec(params=theta, noise_std=float(noise),
                   force_limit=_positive_number(table, "force_limit", defaults.force_limit),
                   track_limit=(None if table.get("track_limit") is None  # None: a stored config
                                else _positive_number(table, "track_limit", 1.0)),
                   terminate_on_track_limit=_flag(table, "terminate_on_track_limit"),
                   param_schedule=_schedule(table.get("param_schedule")),
                   mass_bounds=_numbers(table.get("mass_bounds", defaults.mass_bounds),
                                        "mass_bounds", 2),
                   length_bounds=_numbers(table.get("length_bounds", defaults.length_bounds),
                                          "length_bounds", 2),
                   initial_state=_numbers(table.get("initial_state", defaults.initial_state),
                                          "initial_state", 4))
    try:
        model = spec.model()
        if spec.terminate_on_track_limit and model.track_limit is None:
            raise ValueError("terminate_on_track_limit needs a track_limit [m]")
    except ValueError as exc:
        raise PresetError(f"[env]: {exc}") from None
    _check_plant(spec)
    return spec


def _positive_number(table: dict[str, Any], key: str, default: float) -> float:
    value = table.get(key, default)
    if (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
            or value <= 0):
        raise PresetError(f"env.{key} must be a finite number > 0, got {value!r}")
    return float(value)


def _check_plant(spec: EnvSpec) -> None:
    """Refuse a plant the agents cannot run (see :data:`PLANT_LIMITS`)."""
    theta_max, noise_max, state_max = PLANT_LIMITS
    if not PLANT_MINIMA["noise_std"] <= spec.noise_std <= noise_max:
        raise PresetError(f"env.noise_std must lie in [{PLANT_MINIMA['noise_std']:g}, "
                          f"{noise_max}], got {quote(spec.noise_std)}: the agents' particle "
                          "filters weigh particles by the Gaussian noise density, which is no "
                          "density at sigma_w = 0")
    for key, most in (("force_limit", MAX_FORCE), ("track_limit", MAX_TRACK)):
        value = getattr(spec, key)
        if value is not None and value > most:
            raise PresetError(f"env.{key} must lie in (0, {most:g}], got {quote(value)}")
    masses = [(k, v) for k, values in (("params", spec.params[:1] if spec.params else ()),
                                       ("mass_bounds", spec.mass_bounds)) for v in values]
    lengths = [(k, v) for k, values in (("params", spec.params[1:] if spec.params else ()),
                                        ("length_bounds", spec.length_bounds)) for v in values]
    for _, theta in spec.param_schedule or ():
        masses.append(("param_schedule", theta[0]))
        lengths.append(("param_schedule", theta[1]))
    for what, pairs, unit in (("mass", masses, "kg"), ("length", lengths, "m")):
        for key, v in pairs:
            if v < PLANT_MINIMA[what]:
                raise PresetError(f"env.{key}: a pole {what} must be >= {PLANT_MINIMA[what]:g} "
                                  f"{unit}, got {quote(v)}")
    scheduled = [v for _, theta in spec.param_schedule or () for v in theta]
    for key, values in (("params", spec.params or ()), ("mass_bounds", spec.mass_bounds),
                        ("length_bounds", spec.length_bounds), ("param_schedule", scheduled)):
        if any(v > theta_max for v in values):
            raise PresetError(f"env.{key} must stay within (0, {theta_max}] (kg or m), got "
                              f"{list(values)}: the plant beyond that is not one the MPC's "
                              "terminal cost and the integrator are checked on")
    if any(abs(v) > state_max for v in spec.initial_state):
        raise PresetError(f"env.initial_state must stay within ±{state_max}, got "
                          f"{list(spec.initial_state)}")


def _flag(table: dict[str, Any], key: str) -> bool:
    value = table.get(key, False)
    if not isinstance(value, bool):
        raise PresetError(f"env.{key} must be true or false, got {value!r}")
    return value


def _schedule(value: Any) -> tuple[tuple[float, tuple[float, float]], ...] | None:
    if value is None:
        return None
    try:
        schedule = ParamSchedule.parse(value)
    except ValueError as exc:
        raise PresetError(f"env.{exc} (e.g. param_schedule = [[2.5, [0.4, 0.5]]])") from None
    return tuple((t, (p.mass, p.length)) for t, p in schedule.changes)


def _tuples(value: Any) -> Any:
    """TOML arrays as tuples (agent configs are frozen dataclasses)."""
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    return value


def _jsonable(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    return value
