# The dense GP critic + actor (the paper's model; the default before the sparse critic): base
# points every 0.5 out to domain_radius + 1, lengthscale 0.75, jitter 1e-2 (the defaults of
# hjb_jax.config.schema.ModelConfig), trained by trainer/default.yaml (40,000 transitions, the QP
# of MATH.md section 2 in the dense basis). 2-D states only. trainer=ppo / sb3_ppo still set
# model.type=ppo (trainer_model/, merged after this group).
type: gp   # (this group's package is model:)
