"""The stable-baselines3 RL baseline (extra ``rl``): training, and the policy agents.

``riskmpc train-rl --algo sac|td3|ppo`` trains (:func:`riskmpc.agents.rl.training.train`,
rl-zoo hyperparameter files: :mod:`riskmpc.agents.rl.hyperparams`);
``make_agent("sac", model, path=None)`` loads the shipped policy
(``policies/sac_hidden_cartpole.zip``, with its learning curve and settings next to it)
or a given SB3 ``.zip``, weights only; :class:`TD3Agent` and :class:`PPOAgent` load the
other two algorithms' (``riskmpc.agents.rl:PPOAgent`` in a preset). stable-baselines3 is
imported only when needed.
"""

from riskmpc.agents.rl.agent import PPOAgent, SACAgent, TD3Agent, shipped_policy_path
from riskmpc.agents.rl.features import PolicyFeatures, TrainingCost, policy_features
from riskmpc.agents.rl.training import TrainSettings, train

__all__ = ["PPOAgent", "PolicyFeatures", "SACAgent", "TD3Agent", "TrainSettings", "TrainingCost",
           "policy_features", "shipped_policy_path", "train"]
