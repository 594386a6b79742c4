# @package _global_
# The double integrator, state (p, w) in R^4 (relative position and velocity), input the
# acceleration, cost 1/2 |a|^2 + q (MATH.md section 8). A 4-D state: the sparse critic on a
# quadratic B-spline grid, coarse (position nodes every 1 m, velocity nodes every 0.75 m/s) so
# that the banded Newton matrix stays affordable, relative speeds up to env.speed_max (1.5).
defaults:
  - override /model: bspline

robot:
  name: double_integrator
model:
  degree: 2
  knot_spacing: 1.0
  speed_spacing: 0.75
  refine: 1.0
trainer:
  n_envs: 2000
  subsolution:
    actor: linear
    actor_cg_iters: 200
