"""The stable-baselines3 RL baseline (extra ``rl``): training, and the ``sac`` agent."""
