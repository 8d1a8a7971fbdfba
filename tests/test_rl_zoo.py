"""``riskmpc train-rl`` with rl-baselines3-zoo conventions: ``--algo sac|ppo|td3``,
``--hyperparams`` (rl-zoo's YAML), SB3's logger (Monitor CSVs, ``progress.csv``,
``--tensorboard``), no progress bar off a terminal, and the result evaluated by the harness."""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from riskmpc.agents.rl.hyperparams import (
    HyperparamsError,
    LinearSchedule,
    algorithm_kwargs,
    parse_policy_kwargs,
    read_hyperparams,
)
from riskmpc.envs import ENV_ID, CartPoleModel
from riskmpc.evaluation.cli import main

PPO_ZOO = f"""\
{ENV_ID}:
  n_timesteps: !!float 2e4
  policy: 'MlpPolicy'
  n_envs: 2
  n_steps: 64
  batch_size: 64
  n_epochs: 2
  learning_rate: lin_1e-3
  policy_kwargs: "dict(log_std_init=-1, activation_fn=nn.ReLU, net_arch=dict(pi=[32], vf=[32]))"
"""


def _sb3_and_yaml() -> None:
    for name in ("stable_baselines3", "torch", "yaml"):
        pytest.importorskip(name, reason='needs the rl extra: pip install "riskmpc[rl]"')


def _write(tmp_path: Path, text: str, name: str = "hp.yml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_policy_kwargs_are_parsed_without_running_code(tmp_path):
    pytest.importorskip("torch", reason='needs the rl extra: pip install "riskmpc[rl]"')
    import torch

    got = parse_policy_kwargs("dict(activation_fn=nn.Tanh, net_arch=dict(pi=[64, 64], vf=[8]),"
                              " log_std_init=-2, ortho_init=False)")
    assert got == {"activation_fn": torch.nn.Tanh, "net_arch": {"pi": [64, 64], "vf": [8]},
                   "log_std_init": -2, "ortho_init": False}
    marker = tmp_path / "ran"
    for text in (f"dict(net_arch=open({str(marker)!r}, 'w'))", "__import__('os')",
                 "dict(activation_fn=nn.Module.__subclasses__)"):
        with pytest.raises(HyperparamsError, match="policy_kwargs"):
            parse_policy_kwargs(text)
    assert not marker.exists()


def test_rl_zoo_files_are_read_by_env_id_and_checked(tmp_path):
    pytest.importorskip("yaml", reason='needs the rl extra: pip install "riskmpc[rl]"')
    hp = read_hyperparams(_write(tmp_path, PPO_ZOO), ENV_ID)
    assert hp["n_timesteps"] == 2e4 and hp["n_steps"] == 64
    kwargs = algorithm_kwargs(hp, n_actions=1)
    assert isinstance(kwargs["learning_rate"], LinearSchedule)
    assert kwargs["learning_rate"](0.5) == pytest.approx(5e-4)  # half-way: half of lin_1e-3
    assert not {"n_timesteps", "n_envs", "policy"} & set(kwargs)
    for text, message in (("Pendulum-v1:\n  n_steps: 8\n", f"no entry '{ENV_ID}'"),
                          (f"{ENV_ID}:\n  normalize: true\n", "'normalize' is not supported"),
                          (f"{ENV_ID}:\n  policy: CnnPolicy\n", "must be 'MlpPolicy'"),
                          ("{[", "is not YAML")):
        with pytest.raises(HyperparamsError, match=message):
            read_hyperparams(_write(tmp_path, text), ENV_ID)
    with pytest.raises(HyperparamsError, match="not a schedule"):
        algorithm_kwargs({"learning_rate": "exp_1e-3"}, n_actions=1)


def test_train_ppo_from_a_zoo_file_logs_and_evaluates(tmp_path, monkeypatch, capsys):
    _sb3_and_yaml()
    from stable_baselines3 import PPO

    from riskmpc.agents.rl import PPOAgent
    from riskmpc.agents.rl.features import policy_features

    out, board = tmp_path / "ppo", tmp_path / "board"
    tensorboard = importlib.util.find_spec("tensorboard") is not None
    code = main(["train-rl", "--algo", "ppo", "--hyperparams", str(_write(tmp_path, PPO_ZOO)),
                 "--timesteps", "256", "--eval-every", "128", "--seed", "1", "--out", str(out)]
                + (["--tensorboard", str(board)] if tensorboard else []))
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "it/s" not in captured.err and "%|" not in captured.err  # stderr is no terminal
    settings = json.loads((out / "settings.json").read_text())["settings"]
    assert settings["algo"] == "ppo" and settings["timesteps"] == 256  # the option wins
    assert settings["n_envs"] == 2 and settings["hyperparams"]["n_steps"] == 64  # the file's
    for i in range(2):  # one Monitor CSV per training env, the env's own reward
        rows = (out / f"{i}.monitor.csv").read_text().splitlines()
        assert rows[1] == "r,l,t" and len(rows) >= 3 and rows[2].split(",")[1] == "100"
    with open(out / "progress.csv", newline="") as fh:
        logged = list(csv.DictReader(fh))
    assert {"eval/mean_cost", "rollout/ep_rew_mean", "time/total_timesteps"} <= set(logged[0])
    if tensorboard:
        assert list((board / "PPO_1").glob("events.out.tfevents.*"))

    # the NumPy actor (ReLU read from the archive) acts as SB3's own predict
    agent = PPOAgent(CartPoleModel(), path=str(out / "model.zip"))
    reference = PPO.load(out / "model.zip", device="cpu")  # our own file: safe to unpickle
    agent.reset(np.zeros(4))
    for x in np.random.default_rng(0).normal(scale=2.0, size=(10, 4)):
        expected = reference.predict(policy_features(x), deterministic=True)[0]
        np.testing.assert_allclose(agent.act(x), expected, atol=1e-5)

    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", str(out / "evaluate.toml"), "--episodes", "1", "--backend",
                 "serial", "--no-progress", "--no-figures", "--out", "run"]) == 0
    (record,) = [json.loads(line) for line in (tmp_path / "run/results.jsonl").open()]
    assert record["agent"] == "ppo-trained" and record["status"] == "ok"


def test_tensorboard_without_the_package_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    _sb3_and_yaml()
    monkeypatch.setitem(sys.modules, "tensorboard", None)
    assert main(["train-rl", "--timesteps", "8", "--out", str(tmp_path / "o"),
                 "--tensorboard", str(tmp_path / "tb")]) == 2
    assert capsys.readouterr().err == ("riskmpc train-rl: error: --tensorboard needs the "
                                       "tensorboard package: pip install tensorboard\n")


def test_policy_agents_need_their_own_algorithm(tmp_path):
    from riskmpc.agents import ConfigError
    from riskmpc.agents.rl import PPOAgent, TD3Agent
    from riskmpc.agents.rl.agent import shipped_policy_path

    with pytest.raises(ConfigError, match="needs path="):
        TD3Agent(CartPoleModel())
    with pytest.raises(ValueError, match="not a PPO policy .it holds a SAC policy, which "
                                         "riskmpc.agents.rl:SACAgent loads"):
        PPOAgent(CartPoleModel(), path=str(shipped_policy_path()))


@pytest.mark.slow  # two trainings (~6 s)
@pytest.mark.parametrize("algo, extra", [
    ("td3", "  noise_type: 'normal'\n  noise_std: 0.1\n  train_freq: [1, 'episode']\n"),
    ("sac", "  ent_coef: 'auto'\n  learning_rate: !!float 7.3e-4\n"),
])
def test_off_policy_zoo_runs_load_as_agents(tmp_path, algo, extra):
    _sb3_and_yaml()
    from stable_baselines3 import SAC, TD3

    from riskmpc.agents.rl.agent import AGENT_CLASSES
    from riskmpc.agents.rl.features import policy_features

    zoo = f"{ENV_ID}:\n  n_timesteps: 300\n  learning_starts: 100\n{extra}"
    out = tmp_path / algo
    assert main(["train-rl", "--algo", algo, "--hyperparams", str(_write(tmp_path, zoo)),
                 "--eval-every", "150", "--out", str(out)]) == 0
    agent = AGENT_CLASSES[algo](CartPoleModel(), path=str(out / "best_model.zip"))
    reference = {"td3": TD3, "sac": SAC}[algo].load(out / "best_model.zip", device="cpu")
    agent.reset(np.zeros(4))
    for x in np.random.default_rng(2).normal(scale=2.0, size=(10, 4)):
        expected = reference.predict(policy_features(x), deterministic=True)[0]
        np.testing.assert_allclose(agent.act(x), expected, atol=1e-4)
