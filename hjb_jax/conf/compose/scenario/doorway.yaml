# @package _global_
# A doorway with an oncoming person (issue 17). Typed by hjb_jax.scenarios.field.Doorway.
# Two walls of wall_size on y = wall_y leave a door of door_width; one person (radius
# person_radius, speed U(speed_range)) starts at x in U(-person_offset, person_offset),
# y in U(person_start) and walks toward -y through the door while the agent crosses upward.
#   hjb-compose scenario=doorway goal=DIR wall=DIR 'people=[A,B,C]'
scenario:
  kind: doorway
  wall_size: [4.0, 0.4]
  wall_y: 5.0
  door_width: 1.6
  person_radius: 0.3
  speed_range: [0.5, 0.7]
  person_start: [7.0, 8.5]
  person_offset: 0.3
  start: [0.0, 0.0]
  goal: [0.0, 10.0]
  goal_size: [2.0, 2.0]
  start_heading: null
  dt: 0.1
  horizon: 400
  u_max: 1.0
  agent_radius: 0.1
# The composer's settings for this scene (command-line keys still win), measured over 500 seeds
# (docs/composition.md): clearance in metres, a slower CBF rate, and the deadlock rule.
clearance: 0.35
c: 0.5
deadlock: tangent
