# hjb-compose: a composed controller on a scenario. Every key is typed by
# hjb_jax.cli.compose.ComposeConfig (unknown keys fail).
defaults:
  - compose_schema
  - _self_                     # first: a scenario may set the composer's keys for its scene (crowd.yaml)
  - scenario: street_crossing
  - robot: single_integrator   # | unicycle (robot.r_omega=0.1) | double_integrator

goal: null        # goal primitive directory (hjb-train element=goal ...)
obstacle: null    # car primitive directory, reused for every car (rotated by pi in -x lanes)
library: null     # a primitive library (hjb-library list LIB): goal and obstacle are then names in it
controller: learned   # learned | exact (the same composer on the exact primitives of MATH.md 4) | oracle
episodes: 100
seed: 0
out_dir: outputs/compose/${controller}-s${seed}
p: 1.0
c: 1.0
V_min: 0.6        # safe set V >= V_min^(1/p) (learned composer)
deadlock: none    # none | tangent: turn the goal input along a binding row that holds the agent from the goal
clearance: null   # metres from the agent's centre (its radius + a margin): each obstacle primitive's level instead of V_min
row_residual: false  # true: tighten each obstacle row by min(r, 0), its primitive's stored HJB residual (trainer.row_residual)
risk:             # risk-aware rows from the primitives' posteriors (trainer.posterior)
  kappa: 0.0      # 0: off; > 0: tighten each obstacle's row by kappa standard deviations
  mode: margin    # margin: V_min + kappa sigma_V | chance: the row's own Gaussian, read at the goal's input
domain_margin: 1.0   # obstacles are trusted to domain_radius - domain_margin
pullback: 0.6      # the goal state is pulled onto this fraction of its domain
oracle_margin: 0.05
cbf_tol: 0.01
figures: true
gif: true
gif_stride: 3
timing_calls: 300

hydra:
  run:
    dir: ${out_dir}
  sweep:
    dir: multirun/compose
    subdir: ${hydra.job.num}
  job:
    chdir: false
