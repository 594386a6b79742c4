# @package _global_
# Circle crossing through a crowd (issue 17). Typed by hjb_jax.scenarios.field.Crowd.
# n_people discs (radius person_radius) start on the circle of radius arena_radius, at least
# spawn_gap metres from the agent's start (0, -R) and from the goal (0, R), and walk across it
# toward the opposite point (heading noise U(-direction_noise, direction_noise) rad) at speeds
# U(speed_range). People serve from a speed family: people='[DIR_0.4,...,DIR_0.9]'.
#   hjb-compose scenario=crowd goal=DIR 'people=[A,B,C]' scenario.n_people=10
scenario:
  kind: crowd
  n_people: 5
  person_radius: 0.3
  speed_range: [0.4, 0.9]
  arena_radius: 4.5
  direction_noise: 0.3
  spawn_gap: 2.0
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
