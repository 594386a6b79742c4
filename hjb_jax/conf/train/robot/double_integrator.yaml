# @package _global_
# The double integrator, state (p, w) in R^4 (relative position and velocity), input the
# acceleration, cost 1/2 |a|^2 + q (MATH.md section 8). A 4-D state: the sparse critic on a
# quadratic B-spline grid, coarse (position nodes every 0.75 m, velocity nodes every 0.75 m/s) so
# that the banded Newton matrix stays affordable, relative speeds up to env.speed_max (1.5), the
# actor by conjugate gradients (no band to factor). Measured on the static rectangle (discount
# 0.1, seed 0, against the 4-D grid reference; 2-core CPU): position nodes every 1 m and 100k
# transitions gave V rel. RMSE 0.145, cosine 0.931; every 0.75 m, 0.143 / 0.928; with 200k
# transitions (the default) 0.131 / 0.933 in 141 s wall; 400k: 0.141 / 0.946. The error sits
# within 1 m of the element (V 0.3 low there, band RMSE 0.43): V jumps at the boundary for a
# velocity pointing away (position-only contact), which a smooth basis cannot follow; refining
# the grid there (model.refine=2) starved the far nodes of data (0.16-0.22).
defaults:
  - override /model: bspline

robot:
  name: double_integrator
model:
  degree: 2
  knot_spacing: 0.75
  speed_spacing: 0.75
  refine: 1.0
trainer:
  n_envs: 4000
  subsolution:
    actor: linear
    actor_cg_iters: 200
