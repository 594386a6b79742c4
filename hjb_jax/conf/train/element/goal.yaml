# The 2x2 goal square.
kind: rectangle
width: 2.0
height: 2.0
velocity: [0.0, 0.0]
role: goal
