"""Agents for the hostile-input tests (tests/test_hostile_inputs.py), importable as
``hostile_agents:Sleeper`` with this folder on ``PYTHONPATH``."""

from __future__ import annotations

import dataclasses
import time

from riskmpc.agents.base import BaseAgent


class Sleeper(BaseAgent):
    """Sleeps ``seconds`` in every ``act`` (a hanging agent)."""

    name = "sleeper"

    @dataclasses.dataclass(frozen=True)
    class Config:
        seconds: float = 3600.0

    def _reset(self, observation, seed):
        pass

    def _act(self, observation):
        time.sleep(self.config.seconds)
        return 0.0


class Stubborn(BaseAgent):
    """Sleeps in ``act`` and swallows whatever interrupts it: only killing its process
    stops it (the process backend's last resort)."""

    name = "stubborn"

    def _reset(self, observation, seed):
        pass

    def _act(self, observation):
        while True:
            try:
                time.sleep(3600)
            except BaseException:  # noqa: BLE001 - the point of this agent
                pass
