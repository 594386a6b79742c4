# The agent is a single integrator: state (x, y), input the velocity (the default).
name: single_integrator
