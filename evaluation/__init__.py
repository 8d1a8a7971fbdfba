"""The shared evaluation harness: episodes, metrics, backends, results, report, CLI.

    from riskmpc.evaluation import evaluate, load_run_config, write_report
    config, warnings = load_run_config("paper", episodes=10)
    result = evaluate(config, Path("runs/paper-10"), backend="process")
    print(write_report(result.out))

Modules: ``presets`` (run configs, TOML), ``seeding`` (common random numbers),
``rollout`` (the one episode loop), ``agent_builder`` (how the harness builds agents),
``episode`` (one (agent, episode) task), ``trajectory`` and ``metrics`` (what an episode
records and scores), ``backends`` (serial / process / dask; ``workers`` and ``lifeline``:
the process pool), ``store`` (the results folder), ``interrupts`` (SIGINT, SIGTERM),
``runner`` (:func:`evaluate`), ``summary``, ``plots``, ``report`` and ``replay``, ``logs``
(messages and progress) and the ``cli_*`` subcommands. Names below are imported on first
use, so ``riskmpc agents`` stays quick to start.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {"evaluate": "runner", "RunResult": "runner",
            "load_run_config": "presets", "parse_run_config": "presets",
            "RunConfig": "presets", "EnvSpec": "presets", "PresetError": "presets",
            "write_report": "report", "ResultsStore": "store", "StoreError": "store",
            "episode_seeds": "seeding", "METRICS": "metrics", "episode_metrics": "metrics",
            "Trajectory": "trajectory", "run_task": "episode", "Task": "episode",
            "run_episode": "rollout", "Step": "rollout"}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'riskmpc.evaluation' has no attribute {name!r}")
    return getattr(importlib.import_module(f"riskmpc.evaluation.{_EXPORTS[name]}"), name)
