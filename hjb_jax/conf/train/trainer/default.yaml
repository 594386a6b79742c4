# GP: the maximal-subsolution QP for V (MATH.md section 2) + Levenberg-Marquardt for u*.
# The budget and trainer.subsolution.* keep the defaults of hjb_jax.config.schema.TrainerConfig
# and hjb_jax.learn.rules.SubsolutionSettings (one epoch of 800 x 50 transitions).
name: default
rule: maximal_subsolution
