# MLP default: the maximal subsolution, solved exactly in a GP basis (model.spacing,
# model.lengthscale, ...) on one batch of 40,000 exploration transitions, then
# projected onto the MLP by Adam: V and grad V (Sobolev fit) and u*
# (hjb_jax.learn.rules.subsolution_distill). The primitive is a plain MLP.
# Measured (static 4x2 rectangle, discount 0.1): V rel. RMSE 0.039, cosine 0.992;
# the car at 0.8, discount 0: 0.051 / 0.995. First-order Adam on the HJB loss
# alone (trainer=mlp_adam) reached 0.42 / 0.90.
name: mlp
rule: distill
# trainer.distill.{fit_steps, fit_batch, lr, w_grad} and trainer.subsolution.* keep their
# defaults (hjb_jax.learn.rules.DistillSettings / SubsolutionSettings).
