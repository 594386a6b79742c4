# @package _global_
# Stable-Baselines3 PPO (the paper's baseline) through the gymnasium face
# (hjb_jax.baselines.sb3; needs pip install '.[sb3]'). Use: hjb-train trainer=sb3_ppo (sets model.type=ppo).
# SB3's defaults (n_steps 2048 in total per rollout, batch 64, 10 epochs, lr 3e-4, tanh MLPs
# 64x64); unroll_length is SB3's n_steps per env, batch = num_envs * unroll_length / num_minibatches.
# Global package: the trainer's keys sit under trainer:; trainer_model/sb3_ppo.yaml sets the PPO
# model (merged after the model group).
trainer:
  name: sb3_ppo
  rule: sb3_ppo
  ppo:
    num_timesteps: 200000
    num_envs: 8
    batch_size: 64
    num_minibatches: 32
    unroll_length: 256
    num_updates_per_batch: 10
    learning_rate: 3e-4
    entropy_cost: 0.0
    normalize_observations: false
    activation: tanh
    # the rest: hjb_jax.config.schema.PPOConfig's defaults
