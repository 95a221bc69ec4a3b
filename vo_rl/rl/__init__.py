"""Reinforcement learning: the gymnasium env, the privileged-critic policy, PPO training and its callbacks, the rollout (controllers, `play`), export."""
