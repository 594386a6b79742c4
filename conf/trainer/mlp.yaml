# MLP: Adam on Eq. (6) + contact + the branch-selection terms (subsolution hinge
# and an annealed push toward larger V).
name: mlp
rule: adam
epochs: 3000
n_envs: 256
n_steps: 16
chunk: 100
lr: 3e-3
lr_end: 1e-4
w_contact: 10.0
w_subsolution: 30.0
w_positivity: 10.0
push_start: 0.1
push_end: 0.003
