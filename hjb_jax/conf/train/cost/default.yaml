# Eq. (2) with q = 0.5 and R = r I, r = 1: the defaults of hjb_jax.config.schema.CostConfig.
{}
