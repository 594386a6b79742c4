# The maximal-subsolution rule for a local basis (model=bspline): one epoch of 8,000 x 50 =
# 400,000 exploration transitions (the GP default takes 40,000), and room for their contacts.
# The refined grid (model.refine=2: 6,536 weights on the default 4x2 element) needs them:
# measured on rectangle seed 1, 200,000 transitions gave V rel. RMSE 0.058 and 400,000 gave
# 0.023 with band RMSE 0.022, level-set gap 0.022 and deficit 0.7% (the unrefined grid at
# 200,000: 0.021, 0.022, 0.012, 2.6%, and 0.04 to 0.07 band RMSE behind a car's corners).
# Per-seed figures: experiments/sweep_bspline.py and the README.
name: bspline
rule: maximal_subsolution
n_envs: 8000
subsolution:
  max_contacts: 24000
  n_positivity: 4000
