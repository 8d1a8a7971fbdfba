"""Test-only agents for the harness tests.

Not a test module: the tests put this folder on the path (``PYTHONPATH`` of a run's
processes, ``monkeypatch.syspath_prepend`` in the test process) and install the agents
below as a plug-in (:func:`tests.helpers.install_distribution`), so the harness finds them
through the ``riskmpc.agents`` entry-point group in this process and in its worker
processes alike. It imports nothing from the test package: the runs load it on its own.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from riskmpc.agents.base import BaseAgent, ConfigError
from riskmpc.agents.diagnostics import AgentTraits

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)


class Box:
    """A credible region: the axis-aligned box [low, high] (2,)."""

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low, self.high = np.asarray(low), np.asarray(high)

    def contains(self, theta: np.ndarray) -> bool:
        return bool(np.all((theta >= self.low) & (theta <= self.high)))


def take_ticket(folder: Path) -> int:
    """The lowest number N whose file ``folder/ticket-N`` this call creates (each N is
    taken once, by one process: the files are created exclusively)."""
    folder.mkdir(parents=True, exist_ok=True)
    n = 0
    while True:
        try:
            (folder / f"ticket-{n}").open("x").close()
            return n
        except FileExistsError:
            n += 1


def wait_for(path: Path) -> None:
    """Return once the file ``path`` exists."""
    while not path.exists():
        time.sleep(0.01)


class SwingUpAgent(BaseAgent):
    """Energy pumping, then a PD catch near q = pi; reports seeded, shrinking fake
    estimates (so the agent seed matters) and a box credible region.

    ``gate`` (a folder, for kill tests) holds its episodes back: each episode takes a
    ticket at its reset (:func:`take_ticket`), and from ticket ``gate_after`` on an episode
    starts only once the file ``gate/open`` exists. So a run of more than ``gate_after``
    such episodes cannot end before the test opens the gate, whatever the machine's speed.
    """

    name = "swingup"

    @dataclasses.dataclass(frozen=True)
    class Config:
        gain: float = 4.0
        delay: float = 0.0  # seconds slept per act
        gate: str = ""  # a folder: the episodes from ticket gate_after on wait for gate/open
        gate_after: int = 0

        def __post_init__(self) -> None:
            if not self.gain > 0:
                raise ConfigError(f"gain must be > 0, got {self.gain}")

    def _reset(self, observation: np.ndarray, seed: int | None) -> None:
        if self.config.gate and take_ticket(Path(self.config.gate)) >= self.config.gate_after:
            wait_for(Path(self.config.gate) / "open")
        self._rng = np.random.default_rng(seed)
        self._k = 0
        self._mid = (self.model.prior_low + self.model.prior_high) / 2

    def _act(self, x: np.ndarray) -> float:
        if self.config.delay:
            time.sleep(self.config.delay)
        self._k += 1
        _, _, q, dq = x
        err = q - math.pi
        if abs(err) < 0.6:
            return -40.0 * err - 8.0 * dq
        m, l, g = 0.2, 0.5, 9.81
        energy = 0.5 * m * l * l * dq * dq - m * g * l * math.cos(q)
        return -10 * self.config.gain * (m * g * l - energy) * math.copysign(
            1.0, dq * math.cos(q) + 1e-9)

    def diagnostics(self) -> dict:
        r = 0.2 * 0.95 ** self._k
        est = self._mid + 0.3 * r * self._rng.standard_normal(2)
        return {"estimate": est, "estimate_low": est - r, "estimate_high": est + r,
                "radius": r, "credible_region": Box(est - r, est + r), "iterations": 3}


class TruthAgent(SwingUpAgent):
    """An oracle: built with the true theta, which it reports as its estimate."""

    name = "truth"
    traits = AgentTraits(requires_true_params=True)

    def __init__(self, model, *, params, **config) -> None:
        super().__init__(model, **config)
        self.params = np.asarray(params, dtype=float)

    def diagnostics(self) -> dict:
        return {"estimate": self.params}


class ZeroForce(BaseAgent):
    """Pushes with 0 N; the reference the misbehaving agents below are compared with. At its
    ``event_step``-th action it also calls :meth:`event`."""

    name = "zero"
    event_step = 3

    def _reset(self, observation: np.ndarray, seed: int | None) -> None:
        self._k = 0

    def _act(self, x: np.ndarray) -> float:
        self._k += 1
        if self._k == self.event_step:
            self.event()
        return 0.0

    def event(self) -> None:
        """What the agent does at that action besides pushing with 0 N: nothing."""


class FailingAgent(ZeroForce):
    """Raises at its 5th action."""

    name = "failing"
    event_step = 5

    def event(self) -> None:
        raise RuntimeError("boom at step 5")


class Exits(ZeroForce):
    """Ends its process at its 3rd action, as a plug-in calling ``os._exit`` would."""

    def event(self) -> None:
        os._exit(3)


class SystemExits(ZeroForce):
    """Raises ``SystemExit(4)`` at its 3rd action."""

    def event(self) -> None:
        raise SystemExit(4)


class KilledOnce(ZeroForce):
    """Its process is killed (SIGKILL, as by the OOM killer) at its 3rd action while the
    file ``marker`` does not exist, which it creates: once per run."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        marker: str = ""

    def event(self) -> None:
        marker = Path(self.config.marker)
        if not marker.exists():
            marker.touch()
            os.kill(os.getpid(), signal.SIGKILL)
