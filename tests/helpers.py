"""What several test modules share (and ``benchmarks/stress_inputs.py``): the test agents'
entry points, a writer of throw-away distributions, an ``.npy`` member that may lie about its
shape, the serial ``evaluate`` command line, a plug-in's source, and the comparison
of two runs' records bit for bit. Fixtures are in ``conftest.py``."""

from __future__ import annotations

import io
import subprocess
import time
from pathlib import Path

import numpy as np

from riskmpc.evaluation.analysis import metrics as M
from riskmpc.evaluation.results.trajectory import Trajectory

#: this folder: on a run's ``PYTHONPATH``, it makes ``test_harness_agents`` and
#: ``hostile_agents`` importable by ``module:Class``
TESTS = Path(__file__).parent

#: The agents of ``test_harness_agents`` by their entry-point names.
TEST_AGENTS = {"swingup": "test_harness_agents:SwingUpAgent",
               "failing": "test_harness_agents:FailingAgent",
               "truth": "test_harness_agents:TruthAgent"}
#: Agents that end their process or raise SystemExit (``test_crash``).
CRASHING_AGENTS = {"zero": "test_harness_agents:ZeroForce", "exits": "test_harness_agents:Exits",
                   "system-exits": "test_harness_agents:SystemExits",
                   "killed-once": "test_harness_agents:KilledOnce"}


def install_distribution(root: Path, name: str, entry_points: dict[str, str],
                         modules: dict[str, str] | None = None) -> Path:
    """Write distribution ``name`` 0.0 into folder ``root`` (to be put on the path), with
    ``entry_points`` (agent name -> ``module:attr``) and optional module sources."""
    info = Path(root) / f"{name.replace('-', '_')}-0.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.0\n")
    lines = ["[riskmpc.agents]"] + [f"{k} = {v}" for k, v in entry_points.items()]
    (info / "entry_points.txt").write_text("\n".join(lines) + "\n")
    for module, source in (modules or {}).items():
        (Path(root) / f"{module}.py").write_text(source)
    return info


def npy_bytes(array: np.ndarray, shape: tuple[int, ...] | None = None) -> bytes:
    """``array`` as an ``.npy`` file's bytes; with ``shape``, a header that lies about it."""
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, array)
    data = buffer.getvalue()
    if shape is not None:
        header = np.lib.format.header_data_from_array_1_0(array)
        header["shape"] = shape
        out = io.BytesIO()
        np.lib.format.write_array_header_1_0(out, header)
        data = out.getvalue() + data[len(data) - array.nbytes:]
    return data


#: ``riskmpc evaluate`` on the serial backend, without progress bars or figures
EVALUATE = ["evaluate", "--backend", "serial", "--no-progress", "--no-figures"]
#: the preset of the ``run`` fixture (``conftest.py``): 3 episodes of ``random``, 5 steps
TINY_RUN = 'episodes = 3\nmax_steps = 5\nagents = ["random"]\n'

#: a plug-in module's source: the agent ``ZeroForce`` (``zero-force``), pushing with 0 N
GOOD = '''
from riskmpc.agents.base import BaseAgent

class ZeroForce(BaseAgent):
    name = "zero-force"

    def _reset(self, observation, seed):
        pass

    def _act(self, observation):
        return 0.0
'''


#: plug-ins that end their process (``os._exit``) or raise ``KeyboardInterrupt`` when
#: imported, built or acting (entry point -> ``module:attr``; ``test_crash`` and
#: ``benchmarks/stress_inputs.py``), with their modules' sources
HOSTILE_PLUGINS = {"exit-import": "p_exit_import:A", "kbd-import": "p_kbd_import:A",
                   "exit-build": "p_hostile:ExitsWhenBuilt", "kbd-act": "p_hostile:InterruptsInAct"}
HOSTILE_MODULES = {"p_exit_import": "import os\nos._exit(7)\n",
                   "p_kbd_import": "raise KeyboardInterrupt\n",
                   "p_hostile": GOOD + '''

class ExitsWhenBuilt(ZeroForce):
    def __init__(self, model, **config):
        import os
        os._exit(5)


class InterruptsInAct(ZeroForce):
    def _act(self, observation):
        raise KeyboardInterrupt
'''}


def comparable(store):
    """Records and trajectories without wall-clock fields: what must be bit-identical."""
    out = {}
    for rec in store.records():
        rec = {k: v for k, v in rec.items() if k not in ("wall_time", "traceback")}
        if rec["metrics"]:
            rec["metrics"] = {k: v for k, v in rec["metrics"].items() if not M.METRICS[k].timing}
        arrays = {}
        if rec["status"] == "ok":
            arrays = {k: v for k, v in store.trajectory(rec).to_arrays().items()
                      if k not in Trajectory.TIMING}
        out[(rec["agent"], rec["episode"])] = (rec, arrays)
    return out


def assert_identical(a, b):
    """Two :func:`comparable` runs hold the same records and arrays, bit for bit."""
    assert a.keys() == b.keys()
    for key in a:
        assert a[key][0] == b[key][0], key
        for name, arr in a[key][1].items():
            np.testing.assert_array_equal(arr, b[key][1][name], err_msg=f"{key} {name}")


def wait_for_lines(path: Path, count: int, proc: subprocess.Popen) -> None:
    """Return once the file ``path`` has ``count`` lines; fail if ``proc`` ends first (or
    after 120 s: a run that hangs)."""
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        if path.exists() and len(path.read_bytes().splitlines()) >= count:
            return
        time.sleep(0.02)
    raise AssertionError(f"{path} did not get {count} lines (the run: {proc.poll()})")
