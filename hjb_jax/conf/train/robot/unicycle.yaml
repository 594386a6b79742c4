# @package _global_
# The unicycle, state (x, y, theta), input (v, omega), cost 1/2 (v^2 + r_omega omega^2) + q
# (MATH.md section 8). A 3-D state: the sparse critic (the dense GP is 2-D only), on a quadratic
# B-spline grid (27 weights per point instead of 64: the Newton matrix costs 5x less to form and
# 3x less to factor), position nodes every 0.5 m, heading nodes every 2 pi / 16, the rows read at
# each step's midpoint (the heading turns within a step), and the actor by one linear least-squares
# solve (trainer.subsolution.actor=linear). Measured on the static rectangle (discount 0.1, seed 0,
# against the 3-D grid reference; 2-core CPU): 8 heading nodes, exploration margin 2, 100k
# transitions gave V rel. RMSE 0.072 (V high by 0.08: the sparse input samples of a 3-D grid);
# margin 1.2: 0.049; 16 heading nodes, 200k transitions: 0.039; with midpoint rows 0.035, policy
# cosine 0.875, 70 s wall (headings on the axes; half a step off them, the evaluation since
# 2026-12-17: 0.034 / 0.898, 74 s). A command-line model=... wins.
# model.reversal=true (V = min(W(x), W(x turned by pi)), W learned from folded transitions: docs/robots.md)
# measured 2026-12-25, static seeds 0 / 1: 0.041 / 0.905 and 0.037 / 0.903 against 0.036 / 0.887 and
# 0.030 / 0.901 without; car seeds 0-2: cosine 0.88-0.89 against 0.84-0.85, V 0.043-0.076 against
# 0.060-0.074; at 100k transitions 0.039 / 0.897 against 0.078 / 0.839; the street crossing no safer
# (collisions 0.11 / 0.14 / 0.32 against 0.06 / 0.20 / 0.22). Not the default: V is no better.
defaults:
  - override /model: bspline

robot:
  name: unicycle
model:
  degree: 2
  knot_spacing: 0.5
  heading_spacing: 0.4
  refine: 1.0
env:
  explore_margin: 1.2   # |u*|_R <= sqrt(2 q) (static): a tighter disc leaves fewer inputs far from u*
trainer:
  n_envs: 4000
  subsolution:
    actor: linear
    actor_cg_iters: 0   # the direct solve (block tridiagonal), as measured
    midpoint: true
