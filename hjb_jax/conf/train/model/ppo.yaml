# @package _global_
# The exported PPO actor-critic (hjb_jax.models.ppo.PPOModel). Its default trainer is
# brax PPO (trainer/ppo.yaml); trainer=sb3_ppo picks Stable-Baselines3. The layer sizes
# are trainer.ppo.policy_hidden / value_hidden.
defaults:
  - override /trainer: ppo

model:
  type: ppo
