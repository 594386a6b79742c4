# The cubic B-spline critic + actor (hjb_jax.models.bspline): local support, sparse QP rows.
# Same default trainer as the GP (trainer.rule=maximal_subsolution); model.knot_spacing and
# model.smoothness keep ModelConfig's defaults.
type: bspline
