# GP: the maximal-subsolution QP for V (MATH.md section 2) + Levenberg-Marquardt for u*.
name: default
rule: maximal_subsolution
epochs: 1
n_envs: 800
n_steps: 50
