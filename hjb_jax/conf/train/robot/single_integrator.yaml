# The point mass, pdot = u (the default; every 2-D figure of the README is this robot's).
name: single_integrator
