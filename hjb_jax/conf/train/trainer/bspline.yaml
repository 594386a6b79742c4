# The maximal-subsolution rule for a local basis (model=bspline): one epoch of 8,000 x 50 =
# 400,000 exploration transitions (the GP default takes 40,000), and room for their contacts.
# The refined grid (model.refine=2: 6,536 weights on the default 4x2 element) needs them, most of
# all near the element: coarser or cheaper settings pass on seed 0 and fail the band bars (band
# RMSE <= 0.03, V = 0.3 level set within 0.05) on other seeds. Measured worst over the car's
# seeds 0-9: knot spacing 0.3 at 200,000 transitions, band RMSE 0.045 and level-set gap 0.056
# (the rectangle's gap 0.096 on seed 1); spacing 0.25 at 300,000, 0.031 and 0.056.
# The actor is one linear solve (trainer.subsolution.actor=linear) by 50 conjugate-gradient
# steps: the policy of 8 Levenberg-Marquardt solves (cosine 0.9989 both on seed 0) in 0.3 s
# instead of 3.9 s. Per-seed figures: experiments/sweep_bspline.py and the README.
name: bspline
rule: maximal_subsolution
n_envs: 8000
subsolution:
  max_contacts: 8000    # measured 1,700 contacts in 400,000 transitions (rectangle)
  n_positivity: 4000
  actor: linear
  actor_cg_iters: 50
  qp_dual_start: 1.0e-3   # 15 interior-point iterations instead of 20-22, same V (rectangle, car)
