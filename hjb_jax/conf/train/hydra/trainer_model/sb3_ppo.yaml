# @package _global_
# trainer=sb3_ppo trains the PPO baseline model, whatever the model group says: config.yaml's defaults
# list merges this after the model group (a trainer group cannot override the later model group in
# Hydra). It sits under hydra/ only so that hjb-train --help, which hides hydra/ groups, does not
# offer it as a group of its own.
model:
  type: ppo
