# @package _global_
# A field of static obstacles (issue 17). Typed by hjb_jax.scenarios.field.Clutter.
# n_obstacles obstacles, obstacle j of shape j mod len(obstacle_shapes), one per cell of a
# grid [columns, rows] over region [x0, y0, x1, y1] (cells drawn per seed), jittered in their
# cell as far as keeps `passage` metres between any two, and turned to random headings.
# One primitive per shape, in order: obstacles='[BOX,POST,ROCK]'.
scenario:
  kind: clutter
  obstacle_shapes:
    - {kind: rectangle, width: 0.8, height: 0.4}
    - {kind: circle, radius: 0.3}
    - {kind: polygon, vertices: [[-0.45, -0.3], [0.45, -0.3], [0.2, 0.35], [-0.3, 0.35]]}
  n_obstacles: 15
  region: [-6.0, 1.5, 6.0, 8.5]
  grid: [6, 3]
  passage: 0.8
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
