# The paper's protocol: Adam on the Eq. (6) loss, 20,000 epochs of at most 100 steps.
name: paper
rule: adam
epochs: 20000
n_envs: 16
n_steps: 100
chunk: 500
first_order:
  lr: 1e-3
  lr_end: 1e-3
  w_contact: 10.0
