# @package _global_
# The double integrator, state (p, w) in R^4 (relative position and velocity), input the
# acceleration, cost 1/2 |a|^2 + q (MATH.md section 8). A 4-D state: the sparse critic on a
# quadratic B-spline grid (position nodes every 0.75 m, velocity nodes every 0.75 m/s), relative
# speeds up to env.speed_max (1.5), the actor by conjugate gradients (no band to factor).
#
# Refined 2x in position near the element (model.refine, as in 2-D), with 600,000 transitions and
# a lighter smoothness penalty. Near the boundary V is steepest (from rest it grows as the square
# root of the distance), a smooth basis has to pass below it there, and the maximal subsolution
# carries that deficit to every state upstream. Measured on the static rectangle (discount 0.1,
# against the 4-D grid reference, 2-core CPU; docs/robots.md has the table): the plain grid gave
# V rel. RMSE 0.130 at 200k transitions and 0.141 at 400k and 600k (more data, lower V); refined
# at 200k it starved the far nodes (0.16-0.22); refined at 600k: 0.086. Refining the velocities
# near 0 as well (model.speed_refine=2) gave 0.091 in twice the time and 1.6 times the memory.
defaults:
  - override /model: bspline

robot:
  name: double_integrator
model:
  degree: 2
  knot_spacing: 0.75
  speed_spacing: 0.75
  refine: 2.0
  smoothness: 0.01
trainer:
  n_envs: 12000
  subsolution:
    actor: linear
    actor_cg_iters: 200
