# The agent is a unicycle: state (x, y, theta), input (v, omega), cost 1/2 (v^2 + r_omega omega^2) + q.
# It starts facing scenario.start_heading (null: facing the goal).
name: unicycle
r_omega: 0.1
