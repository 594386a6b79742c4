# The agent is a double integrator: state (x, y, vx, vy), input the acceleration; it starts at rest.
name: double_integrator
