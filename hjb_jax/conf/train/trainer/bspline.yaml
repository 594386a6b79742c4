# The maximal-subsolution rule for a local basis (model=bspline): one epoch of 4,000 x 50 =
# 200,000 exploration transitions (the GP default takes 40,000), and room for their contacts.
# Measured, static 4x2 rectangle, seeds 0-4: V rel. RMSE median 0.032 (worst 0.043), cosine
# >= 0.990; at 40,000 transitions the same basis gave 0.09 (knot spacing 0.3) and at spacing 0.4
# more data stopped helping (0.064).
name: bspline
rule: maximal_subsolution
n_envs: 4000
subsolution:
  max_contacts: 12000
  n_positivity: 4000
