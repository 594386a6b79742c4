# @package _global_
# The double integrator, state (p, w) in R^4 (relative position and velocity), input the
# acceleration, cost 1/2 |a|^2 + q (MATH.md section 8). A 4-D state: the sparse critic on a
# quadratic B-spline grid (position nodes every 0.75 m, velocity nodes every 0.75 m/s), relative
# speeds up to env.speed_max (1.5), the actor by conjugate gradients (no band to factor).
#
# Refined near the element in position (model.refine) AND near zero relative velocity
# (model.speed_refine), both 2x, with 600,000 transitions. Near the boundary V is steepest where
# the velocity is small (from rest it grows as the square root of the distance), a smooth basis
# has to pass below it there, and the maximal subsolution carries that deficit to every state
# upstream. Measured on the static rectangle (discount 0.1, against the 4-D grid reference,
# 2-core CPU; docs/robots.md has the table): the plain 0.75 grid gave V rel. RMSE 0.130 at 200k
# transitions, 0.141 at 400k (more data, lower V); finer velocity nodes everywhere
# (speed_spacing 0.5) 0.131; velocity refinement alone 0.132 (200k), 0.122 (300k); position
# refinement alone starved the far nodes at 200k (0.16-0.22). Both together at 600k: 0.091.
defaults:
  - override /model: bspline

robot:
  name: double_integrator
model:
  degree: 2
  knot_spacing: 0.75
  speed_spacing: 0.75
  refine: 2.0
  speed_refine: 2.0
  speed_refine_halfwidth: 0.6
  smoothness: 0.01
trainer:
  n_envs: 12000
  subsolution:
    actor: linear
    actor_cg_iters: 200
