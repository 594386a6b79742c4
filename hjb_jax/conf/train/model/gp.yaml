# The GP critic + actor (the default). model.type is the schema's default, gp: not set here, so that
# trainer=ppo / sb3_ppo (listed before model in config.yaml) can set it to ppo.
spacing: 0.5
lengthscale: 0.75
base_margin: 1.0
jitter: 1e-2
