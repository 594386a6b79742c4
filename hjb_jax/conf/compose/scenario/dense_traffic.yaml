# @package _global_
# Dense traffic (issue 17): the street crossing with 2 m between consecutive cars (bumper to
# bumper; car_gap is the distance between car centres, 4 m car + 2 m), 6 cars per lane, the
# per-car jitter cut to 0.5 m so that cars never overlap, and a longer horizon for the waits.
# Typed by hjb_jax.scenarios.street.StreetCrossing like street_crossing.yaml: any number of
# lanes and directions (lane_y, lane_direction), any gap above car_size[0] + 2 car_jitter.
#   hjb-compose scenario=dense_traffic 'scenario.lane_y=[3,7,11]' 'scenario.lane_direction=[1,-1,1]' scenario.goal=[0,14]
scenario:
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
# The composer's settings for this scene (command-line keys still win), measured over 500 seeds
# (docs/composition.md):
# - clearance 0.2: 0.2 m from the agent's centre, its radius plus 0.1 m (level 0.44 for the exact
#   car at 0.8). The street's V_min = 0.6 lies 1.25 m ahead of a car at 0.8 and 0.29 m behind one
#   (Eq. (9)), which leaves 0.46 m of a 2 m gap; at 0.44 it is 0.92 and 0.22 m, leaving 0.86 m.
#   At V_min 0.6 the agent waited for the gaps that the jitter widens: 0.898 success (exact
#   primitives) against 0.996 at this clearance, 0 collisions in both.
# - deadlock tangent: with three lanes the learned composer stood ahead of a car in a lane
#   (0.804 success, the same at 600 steps); the rule frees it (0.978). With two lanes it changes
#   little (0.992 -> 0.996 learned, seed 0).
clearance: 0.2
deadlock: tangent
