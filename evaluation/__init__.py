"""The shared evaluation harness: episodes, metrics, backends, results, report, CLI.

    from riskmpc.evaluation import evaluate, load_run_config, write_report
    config, warnings = load_run_config("paper", episodes=10)
    result = evaluate(config, Path("runs/paper-10"), backend="process")
    print(write_report(result.out))

Sub-packages by role, their imports pointing one way (``tests/test_layering.py``):
``config`` (presets, overrides, the agents a preset selects and how they are built,
seeds) <- ``results`` (the results folder, trajectories, provenance) <- ``analysis``
(metrics, summaries, statistics, claims) <- ``run`` (the episode loop, tasks, backends,
workers, runner) and ``report`` (tables, figures, replay) <- ``studies`` (sweeps) <-
``commands`` (the CLI's subcommands; ``cli`` is the entry). Names below are imported on
first use, so ``riskmpc agents`` stays quick to start.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {"evaluate": "run.runner", "RunResult": "run.runner",
            "load_run_config": "config.presets", "parse_run_config": "config.presets",
            "RunConfig": "config.presets", "EnvSpec": "config.presets",
            "PresetError": "config.presets", "write_report": "report.report",
            "ResultsStore": "results.store", "StoreError": "results.store",
            "episode_seeds": "config.seeding", "METRICS": "analysis.metrics",
            "episode_metrics": "analysis.metrics", "Trajectory": "results.trajectory",
            "run_task": "run.episode", "Task": "run.episode", "run_episode": "run.rollout",
            "Step": "run.rollout"}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'riskmpc.evaluation' has no attribute {name!r}")
    return getattr(importlib.import_module(f"riskmpc.evaluation.{_EXPORTS[name]}"), name)
