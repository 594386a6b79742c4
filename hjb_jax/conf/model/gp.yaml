type: gp
spacing: 0.5
lengthscale: 0.75
base_margin: 1.0
jitter: 1e-2
