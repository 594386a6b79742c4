# Street crossing with two-way traffic (after the paper's figure). Typed by
# hjb_jax.scenarios.street.StreetCrossing. Lanes at y = 3 (cars towards +x) and y = 7
# (towards -x) cover y in [2, 4] and [6, 8]; the agent starts at (0, 0) and the
# 2x2 goal square sits at (0, 10). The street wraps at cars_per_lane * car_gap.
kind: street
lane_y: [3.0, 7.0]
lane_direction: [1, -1]
car_speed: 0.8
cars_per_lane: 4
car_gap: 10.0
car_jitter: 1.0
car_size: [4.0, 2.0]
start: [0.0, 0.0]
start_heading: null   # the unicycle's start heading (rad); null: facing the goal
goal: [0.0, 10.0]
goal_size: [2.0, 2.0]
dt: 0.1
horizon: 300
u_max: 1.0
agent_radius: 0.1
