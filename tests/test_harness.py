"""The evaluation harness: seeds, metrics, results store, resume, backends, presets, report."""

from __future__ import annotations

import csv
import dataclasses
import importlib
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from riskmpc.envs.model import CartPoleModel
from riskmpc.evaluation.analysis import metrics as M
from riskmpc.evaluation.analysis.summary import describe, metric_values, paired_tests, summarise
from riskmpc.evaluation.config.agent_builder import check_agents
from riskmpc.evaluation.config.presets import PresetError, load_run_config, parse_run_config, read_preset
from riskmpc.evaluation.config.seeding import episode_seeds
from riskmpc.evaluation.report.report import write_report
from riskmpc.evaluation.results.store import ResultsStore, StoreError, strict_json
from riskmpc.evaluation.results.trajectory import TrajectoryRecorder
from riskmpc.evaluation.run.episode import run_task, tasks_for
from riskmpc.evaluation.run.runner import evaluate

from .helpers import TEST_AGENTS, TESTS, assert_identical, comparable, install_distribution, wait_for_lines


@pytest.fixture(scope="module")
def plugins(tmp_path_factory):
    """The test agents of ``test_harness_agents`` installed as a plug-in, here and in
    every child process."""
    mp = pytest.MonkeyPatch()
    root = tmp_path_factory.mktemp("plugins")
    path = os.pathsep.join(p for p in (str(root), str(TESTS), os.environ.get("PYTHONPATH")) if p)
    mp.setenv("PYTHONPATH", path)
    mp.syspath_prepend(str(TESTS))
    mp.syspath_prepend(str(root))
    install_distribution(root, "harness-test-agents", TEST_AGENTS)
    importlib.invalidate_caches()
    yield root
    mp.undo()


def config_of(agents, episodes=3, params=(0.2, 0.5), **extra):
    raw = {"episodes": episodes, "agents": list(agents),
           "env": {"params": "prior" if params is None else list(params)}, **extra}
    config, _ = parse_run_config("test", raw)
    return config


# --- seeds -------------------------------------------------------------------------------
def test_seeds_depend_only_on_root_and_episode():
    forward = [episode_seeds(7, e) for e in range(5)]
    backward = [episode_seeds(7, e) for e in reversed(range(5))][::-1]
    assert forward == backward
    assert len({s.env for s in forward}) == 5
    for s in forward:
        assert len({s.env, s.theta, s.agent}) == 3
    assert episode_seeds(8, 0) != episode_seeds(7, 0)
    with pytest.raises(ValueError, match=">= 0"):
        episode_seeds(-1, 0)


def test_episode_result_does_not_depend_on_order_or_batch(plugins):
    config = config_of(["swingup"], episodes=4, params=None)
    tasks = tasks_for(config, [("swingup", e) for e in range(4)])
    in_order = [run_task(t) for t in tasks]
    alone = run_task(tasks_for(config, [("swingup", 2)])[0])
    for name in ("states", "estimate", "actions"):
        np.testing.assert_array_equal(getattr(in_order[2].trajectory, name),
                                      getattr(alone.trajectory, name))
    assert in_order[2].record["metrics"]["total_cost"] == alone.record["metrics"]["total_cost"]


def test_every_agent_meets_the_same_truth_and_noise(plugins, tmp_path):
    config = config_of(["swingup", "random"], episodes=3, params=None)
    evaluate(config, tmp_path / "run", backend="serial", progress=False)
    store = ResultsStore.open(tmp_path / "run")
    model = config.env.model()
    by_episode = {}
    for rec in store.records():
        traj = store.trajectory(rec)
        theta = np.array(rec["theta_true"])
        assert model.in_support(theta)
        noise = traj.states[1:] - model.step(traj.states[:-1], traj.actions, theta)
        by_episode.setdefault(rec["episode"], []).append((theta, noise, rec["seeds"]))
    thetas = [runs[0][0] for runs in by_episode.values()]
    assert len({tuple(t) for t in thetas}) == 3  # drawn per episode
    for runs in by_episode.values():
        (t0, w0, s0), (t1, w1, s1) = runs
        np.testing.assert_array_equal(t0, t1)
        np.testing.assert_allclose(w0, w1, atol=1e-12)  # same noise despite different forces
        assert s0 == s1
        assert 0.005 < np.std(w0) < 0.02  # sigma_w = 0.01: the noise really is there


# --- metrics -----------------------------------------------------------------------------
def synthetic(q_post, estimate=None, covered=None, p_post=None, track=math.inf):
    """A trajectory with the given post-step angles (T,), at rest at p = 0 (or the
    post-step cart positions ``p_post``, on a track ``|p| <= track``), u = 0."""
    model = CartPoleModel()
    theta = np.array([0.2, 0.5])
    rec = TrajectoryRecorder(np.zeros(4), theta)
    prev = np.zeros(4)
    for k, q in enumerate(q_post):
        state = np.array([0.0 if p_post is None else p_post[k], 0.0, q, 0.0])
        cost = float(model.stage_cost(prev, 0.0))
        diag = {} if estimate is None else {
            "estimate": estimate, "radius": 0.1, "iterations": 3, "solve_time": 0.01,
            "solver_failures": 2 if q > 3 else 0, "degenerate": q > 3 and prev[2] == 0.0}
        rec.add(state=state, info={"applied_force": 0.0, "stage_cost": cost,
                                   "constraint_violation": abs(q) > math.pi,
                                   "track_violation": abs(state[0]) > track},
                diagnostics=diag, act_time=1e-3, step_time=1e-4)
        prev = state
    return rec.finish(covered)


def test_metrics_of_a_known_trajectory():
    q = np.r_[np.zeros(59), np.full(41, math.pi + 0.1)]
    traj = synthetic(q, estimate=[0.25, 0.5], covered=True)
    m = M.episode_metrics(traj, dt=0.05)
    assert m["tracking_error"] == pytest.approx((59 * math.pi ** 2 + 41 * 0.01) / 100)
    assert m["violations"] == 41
    assert m["success"] == 1.0
    assert m["time_to_upright"] == pytest.approx(60 * 0.05)
    assert m["estimation_error"] == pytest.approx(0.05)
    assert m["rel_error_mass"] == pytest.approx(0.25) and m["rel_error_length"] == 0.0
    assert m["coverage"] == 1.0 and m["final_radius"] == 0.1
    # total cost: 1 step at the start state x0 = 0 and 99 more at the post-step states
    model = CartPoleModel()
    expected = float(model.stage_cost(np.zeros(4), 0.0)) * 60 + 40 * float(
        model.stage_cost(np.array([0, 0, math.pi + 0.1, 0]), 0.0))
    assert m["total_cost"] == pytest.approx(expected)
    assert m["act_time_median"] == pytest.approx(1e-3)
    assert m["iterations_mean"] == 3.0 and m["degenerate_steps"] == 1.0
    assert m["solver_failures"] == 2.0 and m["solve_time_median"] == pytest.approx(0.01)


def test_safe_early_violations_and_the_cost_of_a_terminated_episode():
    model = CartPoleModel()
    up = np.full(100, math.pi - 0.1)
    # on the track throughout, one angle violation at step 5 and one at step 30
    q = up.copy()
    q[[4, 29]] = math.pi + 0.05
    m = M.episode_metrics(synthetic(q, p_post=np.full(100, 0.2), track=0.3), dt=0.05,
                          model=model, max_steps=100)
    assert m["safe"] == 1.0 and m["terminated"] == 0.0 and m["success"] == 1.0
    assert m["early_violations"] == 1.0  # step 5 is in the first second (20 steps), 30 is not
    # off the track at steps 3-4 and back, not terminated: unsafe, two early violations
    p = np.full(100, 0.2)
    p[2:4] = 0.35
    m = M.episode_metrics(synthetic(up, p_post=p, track=0.3), dt=0.05, model=model, max_steps=100)
    assert m["safe"] == 0.0 and m["terminated"] == 0.0 and m["early_violations"] == 2.0
    assert m["success"] == 1.0
    # terminated after 30 steps off the track: unsafe, no success, and the 70 steps it did
    # not run count at the stage cost of its last state
    short = synthetic(up[:30], p_post=np.r_[np.zeros(29), 0.4], track=0.3)
    m = M.episode_metrics(short, dt=0.05, model=model, max_steps=100)
    last = np.array([0.4, 0.0, math.pi - 0.1, 0.0])
    ran = float(np.sum(short.stage_costs))
    assert m["terminated"] == 1.0 and m["safe"] == 0.0 and m["success"] == 0.0
    assert m["total_cost"] == pytest.approx(ran + 70 * float(model.stage_cost(last, 0.0)))
    assert m["total_cost"] > ran
    # without the time limit the episode is taken as it ran
    assert M.episode_metrics(short, dt=0.05, model=model)["total_cost"] == pytest.approx(ran)
    # on an unbounded track every episode that ran to its end is safe
    assert M.episode_metrics(synthetic(up), dt=0.05, max_steps=100)["safe"] == 1.0


def test_success_and_time_to_upright_edge_cases():
    late = np.r_[np.zeros(85), np.full(15, math.pi)]  # up for the last 15 steps only
    m = M.episode_metrics(synthetic(late), dt=0.05)
    assert m["success"] == 0.0 and m["time_to_upright"] == pytest.approx(86 * 0.05)
    fell = np.r_[np.full(99, math.pi), [0.0]]
    m = M.episode_metrics(synthetic(fell), dt=0.05)
    assert m["success"] == 0.0 and math.isnan(m["time_to_upright"])
    up = np.full(100, math.pi - 0.19)
    m = M.episode_metrics(synthetic(up), dt=0.05)
    assert m["success"] == 1.0 and m["time_to_upright"] == pytest.approx(0.05)


def test_missing_diagnostics_give_nan_and_null():
    m = M.episode_metrics(synthetic(np.zeros(100)), dt=0.05)
    for key in ("estimation_error", "estimation_error_mean", "coverage", "final_radius",
                "rel_error_mass", "solver_failures", "iterations_mean", "degenerate_steps",
                "solve_time_median"):
        assert math.isnan(m[key]), key
    line = strict_json({"metrics": m})
    assert json.loads(line)["metrics"]["estimation_error"] is None


def test_total_cost_is_the_paper_cost_of_the_real_trajectory(plugins):
    config = config_of(["swingup"], episodes=1)
    out = run_task(tasks_for(config, [("swingup", 0)])[0])
    traj, model = out.trajectory, config.env.model()
    paper = model.stage_cost(traj.states[:-1], traj.actions).sum()
    assert out.record["metrics"]["total_cost"] == pytest.approx(paper, rel=1e-12)
    assert out.record["metrics"]["violations"] == np.sum(np.abs(traj.states[1:, 2]) > math.pi)
    assert out.record["metrics"]["coverage"] in (0.0, 1.0)


# --- results store -----------------------------------------------------------------------
def _never(name):
    raise AssertionError(f"non-strict JSON constant {name}")


def test_results_are_strict_json_with_nulls(plugins, tmp_path):
    evaluate(config_of(["random", "swingup"], episodes=2), tmp_path, backend="serial",
             progress=False)
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    assert len(lines) == 4
    records = [json.loads(line, parse_constant=_never) for line in lines]
    rnd = next(r for r in records if r["agent"] == "random")
    assert rnd["metrics"]["estimation_error"] is None
    assert rnd["status"] == "ok" and Path(tmp_path / rnd["trajectory"]).is_file()


def test_store_refuses_to_mix_runs(plugins, tmp_path):
    config = config_of(["random"], episodes=2)
    evaluate(config, tmp_path, backend="serial", progress=False)
    with pytest.raises(StoreError, match="--resume"):
        evaluate(config, tmp_path, backend="serial", progress=False)
    with pytest.raises(StoreError, match=r"different config \(differs in \['seed'\]\)"):
        evaluate(config_of(["random"], episodes=2, seed=5), tmp_path, backend="serial",
                 resume=True, progress=False)
    with pytest.raises(StoreError, match="not a riskmpc results folder"):
        evaluate(config, tmp_path / "missing", backend="serial", resume=True, progress=False)


def test_truncated_last_line_is_dropped_reported_and_rerun(plugins, tmp_path):
    config = config_of(["random"], episodes=3)
    evaluate(config, tmp_path / "ref", backend="serial", progress=False)
    evaluate(config, tmp_path / "cut", backend="serial", progress=False)
    path = tmp_path / "cut" / "results.jsonl"
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(b"".join(lines[:2]) + lines[2][:40])  # killed while writing line 3
    reader = ResultsStore.open(tmp_path / "cut")  # a report during a run: reads, never cuts
    assert len(reader.records()) == 2 and "incomplete last line" in reader.notes[0]
    assert path.read_bytes().endswith(lines[2][:40])
    result = evaluate(config, tmp_path / "cut", backend="serial", resume=True, progress=False)
    assert result.ran == 1 and result.skipped == 2
    assert any("truncated last line" in n for n in result.notes)
    assert_identical(comparable(ResultsStore.open(tmp_path / "ref")),
                     comparable(ResultsStore.open(tmp_path / "cut")))
    path.write_bytes(b"{not json\n" + path.read_bytes())
    reader = ResultsStore.open(tmp_path / "cut")  # a report skips the line and says so
    assert len(reader.records()) == 3 and "line 1 skipped: not valid JSON" in reader.notes[0]
    with pytest.raises(StoreError, match="line 1 is not valid JSON"):
        ResultsStore.open(tmp_path / "cut", writer=True)


def test_one_writer_at_a_time(tmp_path):
    config = config_of(["random"], episodes=1)
    writer = ResultsStore.create(tmp_path, config.to_json())
    with pytest.raises(StoreError, match=r"is being written by another process \(pid \d+"):
        ResultsStore.open(tmp_path, config.to_json(), writer=True)
    outcome = run_task(tasks_for(config, [("random", 0)])[0])
    with pytest.raises(StoreError, match="opened for reading"):
        ResultsStore.open(tmp_path).add(outcome.record, outcome.trajectory)
    writer.close()
    ResultsStore.open(tmp_path, config.to_json(), writer=True).close()


def test_duplicate_results_are_ignored(plugins, tmp_path):
    config = config_of(["random"], episodes=1)
    store = ResultsStore.create(tmp_path, config.to_json())
    outcome = run_task(tasks_for(config, [("random", 0)])[0])
    assert store.add(outcome.record, outcome.trajectory)
    assert not store.add(outcome.record, outcome.trajectory)  # a Dask task that ran twice
    assert len((tmp_path / "results.jsonl").read_text().splitlines()) == 1


def test_kill_and_resume_equals_an_uninterrupted_run(plugins, tmp_path):
    """Killed in the middle: the swingup episodes from the 4th on wait for a gate the test
    opens only after the kill, so the run has written 3 to 9 of its 12 records."""
    gate = tmp_path / "gate"
    preset = tmp_path / "slow.toml"
    preset.write_text('episodes = 6\nagents = ["swingup", "random"]\n[env]\nparams = "prior"\n'
                      f'[agent.swingup]\ngate = "{gate}"\ngate_after = 3\n')
    config, _ = load_run_config(str(preset))
    fast = dataclasses.replace(config, agent_configs={})  # the gate only holds episodes back
    evaluate(fast, tmp_path / "ref", backend="serial", progress=False)
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "riskmpc.evaluation.cli", "evaluate",
                             str(preset), "--out", str(out), "--workers", "2", "--no-progress"],
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    results = out / "results.jsonl"
    wait_for_lines(results, 3, proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    (gate / "open").touch()  # the resumed run's episodes go through
    done_before = len(results.read_bytes().splitlines())
    assert 3 <= done_before <= 9, "the run must be killed in the middle"
    with open(results, "ab") as fh:
        fh.write(b'{"agent": "swingup", "epis')  # and a line cut in half
    result = evaluate(config, out, backend="process", workers=2, resume=True, progress=False)
    assert result.ran == 12 - done_before and result.failed_total == 0
    keys = [(json.loads(l)["agent"], json.loads(l)["episode"])
            for l in results.read_text().splitlines()]
    assert len(keys) == len(set(keys)) == 12  # nothing twice
    assert_identical(comparable(ResultsStore.open(tmp_path / "ref")),
                     comparable(ResultsStore.open(out)))


# --- backends ----------------------------------------------------------------------------
def _run_on(backend, tmp_path, plugins, **kwargs):
    config = config_of(["swingup", "random", "truth"], episodes=4, params=None)
    out = tmp_path / backend
    evaluate(config, out, backend=backend, progress=False, **kwargs)
    return comparable(ResultsStore.open(out))


def test_serial_and_process_backends_are_bit_identical(plugins, tmp_path):
    assert_identical(_run_on("serial", tmp_path, plugins),
                     _run_on("process", tmp_path, plugins, workers=2))


@pytest.mark.slow  # long: runs in CI's slow pass (pytest -m slow)
def test_dask_cluster_is_bit_identical(plugins, tmp_path):
    """``--scheduler ADDRESS``: join a running 2-worker cluster of processes."""
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        dask = _run_on("dask", tmp_path, plugins, scheduler=cluster.scheduler_address)
    assert_identical(_run_on("serial", tmp_path, plugins), dask)


@pytest.mark.slow
def test_dask_local_cluster_is_bit_identical(plugins, tmp_path):
    """No address: the backend starts (and stops) its own local cluster."""
    pytest.importorskip("dask.distributed")
    assert_identical(_run_on("serial", tmp_path, plugins),
                     _run_on("dask", tmp_path, plugins, workers=2))


def test_backend_arguments_are_checked():
    from riskmpc.evaluation.run.backends import run_tasks

    with pytest.raises(ValueError, match="choose one of"):
        run_tasks([], "threads")
    with pytest.raises(ValueError, match="--scheduler needs --backend dask"):
        run_tasks([], "process", scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(ValueError, match="workers must be >= 1"):
        run_tasks([], "process", workers=0)


# --- failures ----------------------------------------------------------------------------
def test_a_failing_agent_fails_alone(plugins, tmp_path):
    result = evaluate(config_of(["swingup", "failing"], episodes=3), tmp_path,
                      backend="process", workers=2, progress=False)
    assert result.failed == result.failed_total == 3
    records = ResultsStore.open(tmp_path).records()
    for rec in records:
        if rec["agent"] == "failing":
            assert rec["status"] == "error" and rec["error"] == "RuntimeError: boom at step 5"
            assert "test_harness_agents.py" in rec["traceback"] and rec["trajectory"] is None
        else:
            assert rec["status"] == "ok"
    write_report(tmp_path, figures=False)
    assert "`failing`: 3 episode(s) failed; first error: RuntimeError: boom at step 5" in (
        tmp_path / "report.md").read_text()


# --- presets -----------------------------------------------------------------------------
@pytest.mark.parametrize("raw, message", [
    ({"episode": 5}, r"unknown key\(s\) \['episode'\] in the preset; allowed: \['agent', "),
    ({"episodes": "ten"}, "'episodes' must be an integer >= 1, got 'ten'"),
    ({"episodes": 0}, "'episodes' must be an integer >= 1"),
    ({"episodes": True}, "'episodes' must be an integer"),
    ({"seed": -3}, "'seed' must be an integer >= 0"),
    ({"max_steps": 2.5}, "'max_steps' must be an integer"),
    ({"description": 3}, "'description' must be a string"),
    ({"env": {"noise": 0.1}}, r"unknown key\(s\) \['noise'\] in \[env\]; allowed: "),
    ({"env": 3}, "must be a table"),
    ({"env": {"params": "posterior"}}, "env.params must be \"prior\" or \\[mass, length\\]"),
    ({"env": {"params": [0.2]}}, "env.params must be a list of 2 finite numbers"),
    ({"env": {"params": [0.2, -0.5]}}, "env.params must be positive"),
    ({"env": {"noise_std": "big"}}, "env.noise_std must be a number >= 0"),
    ({"env": {"noise_std": -0.1}}, r"\[env\]: noise_std must be finite and >= 0"),
    ({"env": {"mass_bounds": [0.5, 0.1]}}, r"\[env\]: mass_bounds is empty or inverted"),
    ({"env": {"initial_state": [0, 0, 0]}}, "env.initial_state must be a list of 4"),
    ({"agents": ["nope"]}, r"unknown agent\(s\) \['nope'\]; installed: \["),
    ({"agents": []}, "'agents' must be \"all\" or a non-empty list"),
    ({"agents": "random"}, "'agents' must be \"all\" or a non-empty list"),
    ({"agents": ["random", "random"]}, "lists an agent twice"),
    ({"agent": {"random": 3}}, "'agent' must hold one table per agent"),
])
def test_bad_presets_are_rejected_with_what_is_allowed(raw, message):
    with pytest.raises(PresetError, match=message):
        parse_run_config("bad", raw)


def test_bad_agent_values_are_rejected_before_running(plugins, tmp_path):
    message = r"\[agent.swingup\]: gain must be > 0"
    config, _ = parse_run_config("bad", {"agents": ["swingup"],
                                         "agent": {"swingup": {"gain": -1.0}}})
    with pytest.raises(PresetError, match=message):
        check_agents(config)
    with pytest.raises(PresetError, match=message):
        evaluate(config, tmp_path, backend="serial", progress=False)
    assert not (tmp_path / "results.jsonl").exists()  # nothing ran


@pytest.mark.parametrize("agents, tables, message", [
    (["swingup"], {"swingup": {"gian": 2.0}},
     r"\[agent.swingup\]: unknown config key\(s\) \['gian'\] for agent 'swingup'; "
     r"allowed: \['delay', 'gain', 'gate', 'gate_after'\]"),
    # a table of an agent the run does not select is checked too
    (["random"], {"oracle": {"n_particles": 100}},
     r"\[agent.oracle\]: unknown config key\(s\) \['n_particles'\] for agent 'oracle'"),
    (["random"], {"risk-avers": {"horizon": 5}},
     r"no agent 'risk-avers'; did you mean \[agent.risk-averse\]\?"),
])
def test_bad_agent_tables_are_rejected_when_read(plugins, agents, tables, message):
    with pytest.raises(PresetError, match=message):
        parse_run_config("bad", {"agents": agents, "agent": tables})


def test_preset_sources(tmp_path):
    with pytest.raises(PresetError,
                       match=r"unknown preset 'papr'; give one of "
                             r"\['default', 'outside', 'paper', 'payload', 'safe', 'track'\]"):
        read_preset("papr")
    with pytest.raises(PresetError, match="does not exist"):
        read_preset(str(tmp_path / "none.toml"))
    (tmp_path / "broken.toml").write_text("episodes = [")
    with pytest.raises(PresetError, match="not valid TOML"):
        read_preset(str(tmp_path / "broken.toml"))
    (tmp_path / "mine.toml").write_text('episodes = 2\nagents = ["random"]\n'
                                        '[agent.absent]\nx = 1\n')
    config, warnings = load_run_config(str(tmp_path / "mine.toml"), seed=4)
    assert (config.name, config.episodes, config.seed, config.agents) == ("mine", 2, 4, ("random",))
    assert warnings == ["[agent.absent] ignored: agent 'absent' is not installed (installed: "
                        f"{sorted(__import__('riskmpc.agents').agents.list_agents())})"]


def test_shipped_presets():
    from riskmpc.evaluation.results.provenance import resolved_agent_config

    config, _ = load_run_config("default")
    assert config.episodes == 50 and config.max_steps == 100
    assert config.agent_configs["risk-averse"]["rule"] == "confidence-sequence"
    assert config.env.params == (0.2, 0.5) and config.env.noise_std == 0.01
    model = config.env.model()
    for name in config.agents:  # default.toml states the agents' own defaults
        assert (resolved_agent_config(name, config.agent_configs.get(name, {}), model)
                == resolved_agent_config(name, {}, model)), name
    _, paper = read_preset("paper")  # the paper's settings, exactly (Section 7)
    assert paper["episodes"] == 50 and paper["max_steps"] == 100
    assert paper["env"] == {"params": [0.2, 0.5], "noise_std": 0.01, "mass_bounds": [0.05, 0.5],
                            "length_bounds": [0.25, 1.0], "initial_state": [0.0] * 4}
    paper, _ = load_run_config("paper")  # what runs: [agents-common] merged per agent
    configs = paper.agent_configs
    for name in ("nominal", "tube", "stochastic", "risk-averse", "oracle"):
        assert configs[name]["horizon"] == 5 and configs[name]["policy"] == "optimal"
    for name in ("nominal", "tube", "stochastic", "risk-averse"):
        assert configs[name]["n_particles"] == 1000
        assert configs[name]["resample_ess"] == 1.0  # resampling at every step
    assert configs["risk-averse"]["credible_level"] == 0.9
    assert configs["risk-averse"]["rule"] == "paper"  # eq. 14 as written
    assert configs["risk-averse"]["hedge"] == "paper"  # the worst case of cost and constraints
    for name in ("nominal", "tube", "stochastic"):
        assert "credible_level" not in configs[name]  # the level is the risk-averse agent's
    assert "n_scenarios" not in configs["nominal"] and "n_particles" not in configs["oracle"]


# --- summary and report ------------------------------------------------------------------
def test_summary_statistics_and_cost_ratios(plugins, tmp_path):
    evaluate(config_of(["swingup", "truth"], episodes=4, params=None), tmp_path,
             backend="serial", progress=False)
    records = ResultsStore.open(tmp_path).records()
    values = metric_values(records, ["swingup", "truth"])
    cost = {(r["agent"], r["episode"]): r["metrics"]["total_cost"] for r in records}
    for e in range(4):
        assert values["swingup"]["oracle_ratio"][e] == cost["swingup", e] / cost["truth", e]
        assert values["truth"]["oracle_ratio"][e] == 1.0
    x = np.array(list(values["swingup"]["total_cost"].values()))
    s = summarise(values)["swingup"]["total_cost"]
    lo, hi = stats.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=stats.sem(x))
    assert (s.n, s.mean, s.std) == (4, pytest.approx(x.mean()), pytest.approx(x.std(ddof=1)))
    assert (s.ci_low, s.ci_high) == (pytest.approx(lo), pytest.approx(hi))
    assert describe([1.0, None, math.nan]).n == 1
    no_oracle = metric_values([r for r in records if r["agent"] == "swingup"], ["swingup"])
    assert no_oracle["swingup"]["oracle_ratio"] == {}


def test_paired_wilcoxon_tests():
    rng = np.random.default_rng(0)
    base = rng.normal(100, 10, 12)
    values = {"risk-averse": {m: dict(enumerate(base - 5 + rng.normal(0, 1, 12)))
                              for m in ("total_cost", "tracking_error", "violations")},
              "nominal": {m: dict(enumerate(base)) for m in ("total_cost", "tracking_error",
                                                             "violations")},
              "tube": {m: dict(enumerate(base[:4])) for m in ("total_cost", "tracking_error",
                                                             "violations")}}
    values["tube"]["violations"] = dict(values["risk-averse"]["violations"])
    tests, note = paired_tests(values, ["risk-averse", "nominal", "tube"])
    assert note is None and len(tests) == 6
    first = tests[0]
    d = np.array(list(values["risk-averse"]["total_cost"].values())) - base
    assert first.baseline == "nominal" and first.metric == "total_cost" and first.n == 12
    assert first.p_value == pytest.approx(stats.wilcoxon(d).pvalue)
    assert first.median_difference == pytest.approx(np.median(d))
    assert tests[3].p_value is None and "4 paired episodes" in tests[3].note
    tests, note = paired_tests({"nominal": values["nominal"]}, ["nominal"])
    assert tests == [] and "'risk-averse' is not in this run" in note


def test_report_writes_tables_and_figures(plugins, tmp_path):
    evaluate(config_of(["swingup", "random", "truth"], episodes=3, params=None), tmp_path,
             backend="serial", progress=False)
    table = write_report(tmp_path)
    assert "total cost" in table and "swingup" in table
    for name in ("summary.md", "summary.csv", "report.md", "metrics.png", "outcomes.png",
                 "angle.png", "estimates.png", "estimation_error.png", "radius.png"):
        data = (tmp_path / name).read_bytes()
        assert data, name
        if name.endswith(".png"):
            assert data[:8] == b"\x89PNG\r\n\x1a\n"
    report = (tmp_path / "report.md").read_text()
    assert "bound) against: `truth`." in report and "![" in report
    csv_rows = (tmp_path / "summary.csv").read_text().splitlines()
    assert csv_rows[0] == "agent,metric,n,mean,median,std,ci95_low,ci95_high,ci_method"
    assert any(r.startswith("random,estimation_error,0,,") for r in csv_rows)
    episodes = list(csv.DictReader((tmp_path / "episodes.csv").open()))
    assert len(episodes) == 9
    row = next(r for r in episodes if r["agent"] == "swingup" and r["episode"] == "1")
    truth = next(r for r in episodes if r["agent"] == "truth" and r["episode"] == "1")
    regret = float(row["total_cost"]) / float(truth["total_cost"])
    assert float(row["oracle_ratio"]) == pytest.approx(regret)
    assert row["true_mass"] == truth["true_mass"] and float(truth["oracle_ratio"]) == 1.0


def test_package_exports_the_harness_lazily():
    import riskmpc.evaluation as evaluation
    from riskmpc.evaluation.run import runner

    assert evaluation.evaluate is runner.evaluate and "write_report" in evaluation.__all__
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = evaluation.nope


def test_fork_server_preload_loads_agents_and_ignores_failures(monkeypatch):
    import importlib

    from riskmpc.evaluation.config import agent_builder
    from riskmpc.evaluation.run import warmup

    agent_builder.agent_class.cache_clear()
    monkeypatch.setenv(warmup.VARIABLE, "random,no-such-agent,,")
    importlib.reload(warmup)  # as the fork server imports it: loads, never raises
    assert warmup.VARIABLE not in __import__("os").environ
    assert agent_builder.agent_class.cache_info().currsize == 1  # random; the unknown one failed


def test_recorder_copies_diagnostics_and_tolerates_bad_values():
    rec = TrajectoryRecorder(np.zeros(4), np.array([0.2, 0.5]))
    estimate = np.array([0.1, 0.6])
    for diagnostics in ({"estimate": estimate, "radius": 0.3},
                        {"estimate": [1, 2], "estimate_low": "junk", "radius": "junk"},
                        {"estimate": np.array([1, 2, 3])}):
        rec.add(state=np.ones(4), info={"applied_force": 1.0, "stage_cost": 2.0,
                                        "constraint_violation": False},
                diagnostics=diagnostics, act_time=1e-3, step_time=1e-4)
        estimate[:] = 9.0  # the agent reuses its array: the record keeps what it saw
    traj = rec.finish(covered=None)
    np.testing.assert_array_equal(traj.estimate[:2], [[0.1, 0.6], [1.0, 2.0]])
    assert np.isnan(traj.estimate[2]).all() and np.isnan(traj.estimate_low[1]).all()
    assert traj.radius[0] == 0.3 and np.isnan(traj.radius[1:]).all()
