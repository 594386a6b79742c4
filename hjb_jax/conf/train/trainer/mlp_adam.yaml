# MLP, first-order only (the previous MLP default; trainer=mlp_adam): Adam on the contact and branch-selection terms (subsolution hinge and an
# annealed push toward larger V) for the critic, and on the Eq. (6) residual with
# the critic held fixed for the actor. Measured on the static 4x2 rectangle:
# V rel. RMSE 0.42, cosine 0.90 in 46 s: below the bar (0.08 / 0.95); see README.
name: mlp_adam
rule: adam
epochs: 1000
n_envs: 256
n_steps: 16
chunk: 100
first_order:
  lr: 3e-3
  lr_end: 1e-4
  w_residual: 0.0
  w_actor_residual: 1.0
  w_contact: 10.0
  w_subsolution: 10.0
  w_positivity: 10.0
  push_start: 1.0
  push_end: 0.01
