# Dense traffic (issue 17): the street crossing with 2 m between consecutive cars (bumper to
# bumper; car_gap is the distance between car centres, 4 m car + 2 m), 6 cars per lane, the
# per-car jitter cut to 0.5 m so that cars never overlap, and a longer horizon for the waits.
# Typed by hjb_jax.scenarios.street.StreetCrossing like street_crossing.yaml: any number of
# lanes and directions (lane_y, lane_direction), any gap above car_size[0] + 2 car_jitter.
#   hjb-compose scenario=dense_traffic 'scenario.lane_y=[3,7,11]' 'scenario.lane_direction=[1,-1,1]' scenario.goal=[0,14]
kind: street
lane_y: [3.0, 7.0]
lane_direction: [1, -1]
car_speed: 0.8
cars_per_lane: 6
car_gap: 6.0
car_jitter: 0.5
car_size: [4.0, 2.0]
start: [0.0, 0.0]
start_heading: null
goal: [0.0, 10.0]
goal_size: [2.0, 2.0]
dt: 0.1
horizon: 400
u_max: 1.0
agent_radius: 0.1
