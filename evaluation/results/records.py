"""What a line of ``results.jsonl`` must be: a record of *this* run.

A record is a JSON object written by :meth:`riskmpc.evaluation.results.store.ResultsStore.add`
from an :class:`~riskmpc.evaluation.run.episode.Outcome`: ``agent`` (one of the run's
agents), ``episode`` (an integer in ``[0, episodes)``), ``seeds`` (those the root seed
gives that episode, :func:`~riskmpc.evaluation.config.seeding.episode_seeds`), ``status``
(``"ok"`` or ``"error"``); an ok record has ``metrics`` and the ``trajectory`` path the
store writes (:func:`trajectory_path`), a failed one an ``error`` and no trajectory.
"""

from __future__ import annotations

import re
from typing import Any

from riskmpc.evaluation.config.bounded_text import quote
from riskmpc.evaluation.config.seeding import episode_seeds

TRAJECTORIES = "trajectories"
STATUSES = ("ok", "error")
_JSON_TYPES = {list: "array", str: "string", type(None): "null", int: "number",
               float: "number", bool: "boolean"}


def check_record(record: Any, config: dict[str, Any]) -> str | None:
    """Why ``record`` (a parsed line of ``results.jsonl``) is not a record of the run
    ``config``, or None if it is one. A value of the line is quoted cut (a line can be
    100 MB: the report's problems and the error line stay short)."""
    if not isinstance(record, dict):
        return f"not a record (a JSON {_JSON_TYPES.get(type(record), 'value')})"
    agent, episode = record.get("agent"), record.get("episode")
    if not isinstance(agent, str) or agent not in config["agents"]:
        return f"agent {quote(agent)} is not one of the run's agents {list(config['agents'])}"
    if type(episode) is not int or not 0 <= episode < config["episodes"]:
        return f"episode {quote(episode)} is not an integer in [0, {config['episodes']})"
    seeds = episode_seeds(int(config["seed"]), episode)
    if record.get("seeds") != {"env": seeds.env, "theta": seeds.theta, "agent": seeds.agent}:
        return f"its seeds are not those of episode {episode} with root seed {config['seed']}"
    status = record.get("status")
    if status not in STATUSES:
        return f"status {quote(status)} is not one of {list(STATUSES)}"
    if status == "ok":
        if not isinstance(record.get("metrics"), dict):
            return "an ok record without metrics"
        if record.get("trajectory") != trajectory_path(agent, episode):
            return (f"trajectory {quote(record.get('trajectory'))} is not the store's path "
                    f"{trajectory_path(agent, episode)!r}")
    elif record.get("trajectory") is not None or not isinstance(record.get("error"), str):
        return "a failed record needs an error message and no trajectory"
    return None


def trajectory_path(agent: str, episode: int) -> str:
    """Where the store keeps the trajectory of (``agent``, ``episode``), relative to the
    folder (POSIX form, as recorded in ``results.jsonl``)."""
    return f"{TRAJECTORIES}/{_safe(agent)}/episode-{episode:05d}.npz"


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)
