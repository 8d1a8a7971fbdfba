"""The stable-baselines3 RL baseline (extra ``rl``): training, and the ``sac`` agent.

``riskmpc train-rl`` trains (:func:`riskmpc.agents.rl.training.train`);
``make_agent("sac", model, path=None)`` loads the shipped policy
(``policies/sac_hidden_cartpole.zip``, with its learning curve and settings next to it)
or a given SB3 ``.zip``, weights only. stable-baselines3 is imported only when needed.
"""

from riskmpc.agents.rl.agent import SACAgent, shipped_policy_path
from riskmpc.agents.rl.features import PolicyFeatures, TrainingCost, policy_features
from riskmpc.agents.rl.training import TrainSettings, train

__all__ = ["PolicyFeatures", "SACAgent", "TrainSettings", "TrainingCost", "policy_features",
           "shipped_policy_path", "train"]
