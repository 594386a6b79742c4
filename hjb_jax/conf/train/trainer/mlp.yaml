# @package _global_
# MLP default: the maximal subsolution, solved exactly in the sparse B-spline basis of the
# default model (model.knot_spacing, model.refine, ...; trainer.distill.teacher=gp: the dense GP
# of model.spacing, model.lengthscale) on one batch of exploration transitions with the
# B-spline trainer's budget and QP settings (trainer/bspline.yaml), then projected onto the MLP
# by Adam: V and grad V (Sobolev fit) and u* (hjb_jax.learn.rules.subsolution_distill). The
# primitive is a plain MLP. First-order Adam on the HJB loss alone (trainer=mlp_adam) reached
# V rel. RMSE 0.42, cosine 0.90 on the static rectangle. Measured figures: the README.
trainer:
  name: mlp
  rule: distill
  n_envs: 8000
  distill:
    teacher: bspline
  subsolution:
    max_contacts: 8000
    n_positivity: 4000
    actor: linear
    actor_cg_iters: 50
    qp_dual_start: 1.0e-3
  # trainer.distill.{fit_steps, fit_batch, lr, w_grad} keep their defaults (DistillSettings)
env:
  explore: u_star   # the B-spline teacher's exploration inputs (model/bspline.yaml)
