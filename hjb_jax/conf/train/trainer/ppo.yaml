# @package _global_
# brax PPO on the discrete-time element task (MATH.md section 7; hjb_jax.baselines.ppo).
# Reward -dt C, contact ends the episode, leaving the disc costs trainer.ppo.exit_penalty
# (null: an upper bound of the cost to go). discounting null: exp(-discount * env.dt), or
# 0.99 when discount = 0. 64x64 networks and lr 1e-3 as measured in shared/NOTES-brax.md.
# `hjb-train trainer=ppo` (or model=ppo) also sets model.type=ppo. Global package: the trainer's
# keys sit under trainer:, and the rule implies the PPO model
# (model/gp.yaml leaves model.type alone, so this wins over model=gp).
trainer:
  name: ppo
  rule: ppo
  ppo:
    num_timesteps: 1000000
    num_envs: 256
    batch_size: 256
    num_minibatches: 8
    unroll_length: 10
    num_updates_per_batch: 4
    learning_rate: 1e-3
    entropy_cost: 1e-3
    discounting: null
    gae_lambda: 0.95
    clipping_epsilon: 0.2
    reward_scaling: 1.0
    normalize_observations: true
    policy_hidden: [64, 64]
    value_hidden: [64, 64]
    activation: swish
    num_evals: 10
    exit_penalty: null
    action_bound: null   # null: u_max; e.g. 3.0 lets |u*| exceed u_max behind a moving element
model:
  type: ppo
