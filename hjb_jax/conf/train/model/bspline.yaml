# @package _global_
# The cubic B-spline critic + actor (hjb_jax.models.bspline): local support, sparse QP rows.
# hjb-train's default model (model=gp: the dense GP). Its default trainer is trainer/bspline.yaml: the
# same maximal-subsolution rule with 10x the GP's data, which the sparse solve can afford and
# the finer basis needs. A command-line trainer=... wins.
defaults:
  - override /trainer: bspline

model:
  type: bspline   # model.knot_spacing (null: from the budget, model.transitions_per_weight=45 per weight; 0.2 at 400,000), model.smoothness (0.05), model.refine (2: twice as fine near the element; 1: off): ModelConfig's defaults
env:
  explore: u_star   # exploration inputs in the disc that holds every u* (hjb_jax.config.build.explore_disc)
