# @package _global_
# The MLP critic + actor. Its default trainer is trainer/mlp.yaml (the QP of the GP
# default needs a model linear in its parameters); a command-line trainer=... wins.
defaults:
  - override /trainer: mlp

model:
  type: mlp   # width 64, depth 2: ModelConfig's defaults
