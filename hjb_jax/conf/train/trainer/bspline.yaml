# The maximal-subsolution rule for a local basis (model=bspline): one epoch of 4,000 x 50 =
# 200,000 exploration transitions (the GP default takes 40,000), and room for their contacts.
# Measured (experiments/sweep_bspline.py, knot spacing 0.2, smoothness 0.05), seeds 0-9: static
# 4x2 rectangle V rel. RMSE median 0.023 (worst 0.026), cosine >= 0.996; car at 0.8 median 0.023
# (worst 0.031). At 40,000 transitions spacing 0.3 gave 0.09; the finer grid needs the data.
name: bspline
rule: maximal_subsolution
n_envs: 4000
subsolution:
  max_contacts: 12000
  n_positivity: 4000
