"""The RL baseline: training CLI, the shipped SAC policy, safe loading, the missing extra.

The shipped policy acts with NumPy, so the tests of acting, features, evaluation and safe
loading run without torch and stable-baselines3; only those marked ``needs_sb3`` (training,
comparisons with SB3/torch) are skipped when the ``rl`` extra is missing.
"""

from __future__ import annotations

import base64
import csv
import functools
import importlib
import io
import json
import math
import pickle
import sys
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import riskmpc.envs
from riskmpc.agents import Agent, ConfigError, make_agent
from riskmpc.agents.rl.agent import shipped_policy_path
from riskmpc.agents.rl.features import PolicyFeatures, TrainingCost, policy_features
from riskmpc.agents.rl.training import make_training_env
from riskmpc.envs import CartPoleModel
from riskmpc.evaluation.cli import main
from riskmpc.evaluation.run.policy_episodes import evaluate_episodes

MODEL = CartPoleModel()


def _importable(name: str) -> bool:
    try:
        importlib.import_module(name)
    except ImportError:
        return False
    return True


@functools.cache
def _sb3_importable() -> bool:
    return _importable("stable_baselines3") and _importable("torch")


# a string condition: evaluated when a marked test runs, so that collecting this module
# (in every pytest-xdist worker) does not import torch (~3 s)
needs_sb3 = pytest.mark.skipif("not _sb3_importable()",
                               reason='needs the rl extra: pip install "riskmpc[rl]"')


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A few hundred SAC steps through the real CLI."""
    pytest.importorskip("stable_baselines3")
    out = tmp_path_factory.mktemp("tiny_run")
    code = main(["train-rl", "--timesteps", "300", "--learning-starts", "100", "--eval-every",
                 "150", "--seed", "3", "--out", str(out), "--no-progress"])
    assert code == 0
    return out


class _Touch:
    """Unpickling this creates ``path``: the stand-in for arbitrary code execution."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


def _rollout_actions(agent, seed: int, steps: int = 30) -> np.ndarray:
    env = gym.make(riskmpc.envs.ENV_ID)
    obs, _ = env.reset(seed=seed)
    agent.reset(obs, seed=seed)
    actions = []
    for _ in range(steps):
        u = agent.act(obs)
        actions.append(u)
        obs, *_ = env.step(u)
    return np.array(actions)


# --- features ----------------------------------------------------------------------------
def test_features_of_upright_and_hanging_states():
    f = policy_features(np.array([[1.0, -2.0, math.pi, 3.0], [0.0, 0.0, -2 * math.pi, 0.0]]))
    assert f.shape == (2, 6) and f.dtype == np.float32
    np.testing.assert_allclose(f[0], [1.0, -2.0, 0.0, -1.0, 0.0, 3.0], atol=1e-6)
    np.testing.assert_allclose(f[1], [0.0, 0.0, 0.0, 1.0, -3 * math.pi, 0.0], atol=1e-6)
    wrapped = PolicyFeatures(gym.make(riskmpc.envs.ENV_ID))
    obs, _ = wrapped.reset(seed=0)
    assert wrapped.observation_space.contains(obs)


@pytest.mark.parametrize("q, expected_angle_cost", [
    (0.0, 10 * math.pi ** 2), (1.0, 10 * (1 - math.pi) ** 2), (3.0, 10 * (3 - math.pi) ** 2),
    (3.3, 10 * (3.3 - math.pi) ** 2 + 5.0), (7.0, 10 * math.pi ** 2 + 5.0),
    (-1.0, 10 * (math.pi ** 2 - 0.5)), (-4.0, 10 * math.pi ** 2 + 5.0)])
def test_training_cost_replaces_only_the_angle_term(q: float, expected_angle_cost: float):
    start = {"initial_state": [0.3, 0.1, q, -0.2]}
    u = np.array([2.0], dtype=np.float32)
    true_env = gym.make(riskmpc.envs.ENV_ID)
    shaped = TrainingCost(gym.make(riskmpc.envs.ENV_ID), back_swing=0.5, violation_cost=5.0)
    true_env.reset(seed=0, options=start)
    shaped.reset(seed=0, options=start)
    true_r, shaped_r = true_env.step(u)[1], shaped.step(u)[1]
    # reward of step k = -cost of x_k: only the angle term 10 (q - pi)^2 is replaced
    assert shaped_r - true_r == pytest.approx(10 * (q - math.pi) ** 2 - expected_angle_cost)
    scaled = make_training_env(0.01, 0.5, 5.0)
    scaled.reset(seed=0, options=start)
    assert scaled.step(u)[1] == pytest.approx(0.01 * shaped_r)


def test_evaluation_reports_the_true_cost():
    env = gym.make(riskmpc.envs.ENV_ID)
    env.reset(seed=4)
    rewards = [env.step(np.zeros(1, dtype=np.float32))[1] for _ in range(100)]
    m = evaluate_episodes(lambda x: np.zeros(1, dtype=np.float32), [4])
    assert m["total_cost"][0] == pytest.approx(-sum(rewards))
    assert m["success"][0] == 0.0 and m["violations"][0] == 0.0
    assert m["tracking_error"][0] == pytest.approx(math.pi ** 2, rel=1e-3)  # hanging still


# --- training ----------------------------------------------------------------------------
@pytest.mark.slow  # long: runs in CI's slow pass (pytest -m slow)
def test_tiny_training_run_writes_a_loadable_model(tiny_run: Path):
    from stable_baselines3 import SAC

    for name in ("model.zip", "best_model.zip", "curve.csv", "curve.png", "settings.json"):
        assert (tiny_run / name).is_file(), name
    with open(tiny_run / "curve.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["timesteps"]) for r in rows] == [150, 300]
    settings = json.loads((tiny_run / "settings.json").read_text())
    assert settings["settings"]["timesteps"] == 300 and settings["settings"]["seed"] == 3
    assert settings["env_id"] == riskmpc.envs.ENV_ID
    agent = make_agent("sac", MODEL, path=str(tiny_run / "model.zip"))
    reference = SAC.load(tiny_run / "model.zip", device="cpu")  # our own file: safe to unpickle
    agent.reset(np.zeros(4))
    for x in np.random.default_rng(0).normal(size=(10, 4)):
        expected = reference.predict(policy_features(x), deterministic=True)[0]
        np.testing.assert_allclose(agent.act(x), expected, atol=1e-5)


@pytest.mark.slow  # needs the tiny training run (slow)
def test_numpy_actor_equals_the_torch_actor(tiny_run: Path):
    import torch

    from riskmpc.agents.rl.actors import NumpyActor
    from riskmpc.agents.rl.policy_archive import (
        build_sac_policy,
        force_space,
        read_policy_arrays,
        read_policy_state,
    )

    actor = build_sac_policy(read_policy_state(tiny_run / "model.zip"), force_space(10.0)).actor
    fast = NumpyActor(read_policy_arrays(tiny_run / "model.zip"))
    feats = policy_features(np.random.default_rng(1).normal(scale=3.0, size=(20, 4)))
    with torch.no_grad():
        mean, log_std, _ = actor.get_action_dist_params(torch.as_tensor(feats))
    for f, m, s in zip(feats, mean.numpy(), log_std.numpy(), strict=False):
        got_mean, got_log_std = fast(f)
        np.testing.assert_allclose(got_mean, m, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got_log_std, s, rtol=1e-5, atol=1e-6)


@needs_sb3
def test_unknown_algorithm_is_a_clear_cli_error(tmp_path: Path, capsys):
    with pytest.raises(SystemExit) as stop:  # argparse's choices: usage and one line, exit 2
        main(["train-rl", "--algo", "dqn", "--out", str(tmp_path), "--no-progress"])
    assert stop.value.code == 2
    assert "invalid choice: 'dqn'" in capsys.readouterr().err


# --- the shipped policy ------------------------------------------------------------------
def test_shipped_policy_acts_in_bounds_and_is_deterministic():
    assert shipped_policy_path().is_file()
    a, b = make_agent("sac", MODEL), make_agent("sac", MODEL, deterministic=True)
    assert isinstance(a, Agent)
    ua, ub = _rollout_actions(a, seed=5), _rollout_actions(b, seed=5)
    assert np.all(np.abs(ua) <= MODEL.force_bound) and ua.dtype == np.float32
    np.testing.assert_array_equal(ua, ub)
    assert np.ptp(ua) > 1.0  # it does something: a swing-up needs large, varied forces


def test_shipped_policy_swings_up_under_prior_drawn_parameters():
    agent = make_agent("sac", MODEL)
    m = evaluate_episodes(agent.act, range(100, 110), reset=lambda x, s: agent.reset(x))
    assert np.mean(m["success"]) >= 0.8  # 100% over seeds 0..49: benchmarks/eval_rl.py
    random_agent = make_agent("random", MODEL)
    floor = evaluate_episodes(random_agent.act, range(100, 110),
                              reset=lambda x, s: random_agent.reset(x, seed=s))
    assert np.mean(m["total_cost"]) < 0.5 * np.mean(floor["total_cost"])


def test_stochastic_policy_is_reproducible_by_seed():
    agent = make_agent("sac", MODEL, deterministic=False)
    first, again = _rollout_actions(agent, seed=1), _rollout_actions(agent, seed=1)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, _rollout_actions(agent, seed=2))


@needs_sb3
def test_sb3_evaluate_policy_drives_the_agent_and_sees_the_env_reward():
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    agent = make_agent("sac", MODEL)
    venv = DummyVecEnv([lambda: Monitor(gym.make(riskmpc.envs.ENV_ID))])
    venv.seed(11)
    mean_reward, _ = evaluate_policy(agent, venv, n_eval_episodes=1, deterministic=True)
    cost = evaluate_episodes(agent.act, [11], reset=lambda x, s: agent.reset(x))["total_cost"][0]
    assert mean_reward == pytest.approx(-cost, rel=1e-6)  # VecEnv rewards are float32


# --- safe loading ------------------------------------------------------------------------
def _write_zip(path: Path, entries: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)
    return path


def _malicious_data(marker: Path) -> bytes:
    blob = base64.b64encode(pickle.dumps(_Touch(marker))).decode()
    return json.dumps({"policy_class": {":type:": "<class 'abc.ABCMeta'>",
                                        ":serialized:": blob}}).encode()


def test_the_payload_is_real(tmp_path: Path):
    marker = tmp_path / "pwned"
    pickle.loads(pickle.dumps(_Touch(marker)))
    assert marker.exists()  # so its absence below means the loader never unpickled it


@needs_sb3
@pytest.mark.filterwarnings("ignore:Detected pickle protocol")  # the raw-pickle case
def test_malicious_archive_is_refused_without_running_code(tmp_path: Path):
    import torch

    marker = tmp_path / "pwned"
    evil_pth = io.BytesIO()
    torch.save({"actor.latent_pi.0.weight": _Touch(marker)}, evil_pth)
    for pth in (evil_pth.getvalue(), pickle.dumps(_Touch(marker))):
        archive = _write_zip(tmp_path / "evil.zip", {"data": _malicious_data(marker),
                                                     "policy.pth": pth})
        with pytest.raises(ValueError, match="not plain weights"):
            make_agent("sac", MODEL, path=str(archive))
        assert not marker.exists()
    with pytest.raises(ValueError, match="no 'policy.pth'"):
        make_agent("sac", MODEL, path=str(_write_zip(tmp_path / "data_only.zip",
                                                     {"data": _malicious_data(marker)})))
    assert not marker.exists()


def test_malicious_data_entry_is_never_unpickled(tmp_path: Path):
    marker = tmp_path / "pwned"
    with zipfile.ZipFile(shipped_policy_path()) as shipped:
        weights = shipped.read("policy.pth")
    archive = _write_zip(tmp_path / "m.zip", {"data": _malicious_data(marker), "policy.pth": weights})
    agent = make_agent("sac", MODEL, path=str(archive))
    np.testing.assert_array_equal(_rollout_actions(agent, 0), _rollout_actions(make_agent("sac", MODEL), 0))
    assert not marker.exists()


@needs_sb3
def test_model_for_other_spaces_is_refused(tmp_path: Path):
    from stable_baselines3 import SAC, TD3

    raw_state_env = gym.make(riskmpc.envs.ENV_ID)  # (4,) state, not the (6,) features
    SAC("MlpPolicy", raw_state_env, device="cpu").save(tmp_path / "raw.zip")
    with pytest.raises(ValueError, match="does not fit this environment"):
        make_agent("sac", MODEL, path=str(tmp_path / "raw.zip"))
    TD3("MlpPolicy", PolicyFeatures(raw_state_env), device="cpu").save(tmp_path / "td3.zip")
    with pytest.raises(ValueError, match="not a SAC policy"):
        make_agent("sac", MODEL, path=str(tmp_path / "td3.zip"))
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not an SB3 model archive"):
        make_agent("sac", MODEL, path=str(tmp_path / "junk.zip"))
    with pytest.raises(ValueError, match="no policy file"):
        make_agent("sac", MODEL, path=str(tmp_path / "missing.zip"))


def test_config_is_validated():
    with pytest.raises(ConfigError, match="allowed"):
        make_agent("sac", MODEL, temperature=1.0)
    with pytest.raises(ConfigError, match="deterministic"):
        make_agent("sac", MODEL, deterministic="yes")


@pytest.mark.slow  # needs the tiny training run (slow)
def test_torch_free_reader_equals_torch_load(tiny_run: Path):
    import torch

    from riskmpc.agents.rl.policy_archive import read_policy_arrays

    for path in (shipped_policy_path(), tiny_run / "model.zip"):
        with zipfile.ZipFile(path) as archive:
            expected = torch.load(io.BytesIO(archive.read("policy.pth")), weights_only=True)
        got = read_policy_arrays(path)
        assert list(got) == list(expected)
        for key, tensor in expected.items():
            assert got[key].dtype == tensor.numpy().dtype
            assert np.array_equal(got[key], tensor.numpy())


def test_acting_needs_neither_torch_nor_sb3_but_training_names_the_extra(monkeypatch):
    from riskmpc.agents.rl import agent as sac_module
    from riskmpc.agents.rl.policy_archive import read_policy_state

    sac_module._load_actor.cache_clear()
    expected = _rollout_actions(make_agent("sac", MODEL), 0)
    sac_module._load_actor.cache_clear()
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    monkeypatch.setitem(sys.modules, "torch", None)
    np.testing.assert_array_equal(_rollout_actions(make_agent("sac", MODEL), 0), expected)
    with pytest.raises(ImportError, match=r'pip install "riskmpc\[rl\]"'):
        read_policy_state(shipped_policy_path())
