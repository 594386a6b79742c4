# The GP critic + actor (the default). model.type is the schema's default, gp: not set here, so that
# trainer=ppo / sb3_ppo (listed before model in config.yaml) can set it to ppo.
# The GP keeps the defaults of hjb_jax.config.schema.ModelConfig: base points every 0.5 out to
# domain_radius + 1, lengthscale 0.75, jitter 1e-2 (model.type defaults to gp).
{}
