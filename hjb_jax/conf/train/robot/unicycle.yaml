# @package _global_
# The unicycle, state (x, y, theta), input (v, omega), cost 1/2 (v^2 + r_omega omega^2) + q
# (MATH.md section 8). A 3-D state: the sparse critic (the dense GP is 2-D only), on a quadratic
# B-spline grid (27 weights per point instead of 64: the Newton matrix costs 5x less to form and
# 3x less to factor), position nodes every 0.5 m, heading nodes every 2 pi / 8, and the actor by
# one linear least-squares solve (trainer.subsolution.actor=linear). A command-line model=... wins.
defaults:
  - override /model: bspline

robot:
  name: unicycle
model:
  degree: 2
  knot_spacing: 0.5
  heading_spacing: 0.8
  refine: 1.0
trainer:
  n_envs: 2000
  subsolution:
    actor: linear
