# @package _global_
# brax PPO on the discrete-time element task (MATH.md section 7; hjb_jax.baselines.ppo).
# Reward -dt C, contact ends the episode, leaving the disc costs trainer.ppo.exit_penalty
# (null: an upper bound of the cost to go). discounting null: exp(-discount * env.dt), or
# 0.99 when discount = 0. 64x64 networks and lr 1e-3 as measured in shared/NOTES-brax.md.
# `hjb-train trainer=ppo` (or model=ppo) also sets model.type=ppo: trainer_model/ppo.yaml, which
# config.yaml's defaults list merges after the model group. Global package: the trainer's keys
# sit under trainer:.
trainer:
  name: ppo
  rule: ppo
  # trainer.ppo.* keep the defaults of hjb_jax.config.schema.PPOConfig (brax's arguments: 1M steps,
  # 256 envs, 64x64 swish networks, lr 1e-3, ...); e.g. trainer.ppo.action_bound=3.0 lets |u*|
  # exceed u_max behind a moving element.
