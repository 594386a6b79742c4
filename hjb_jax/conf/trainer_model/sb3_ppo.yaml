# @package _global_
# trainer=ppo implies the PPO actor-critic model (conf/config.yaml picks trainer_model/<trainer>).
model:
  type: ppo
