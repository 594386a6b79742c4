kind: circle
radius: 1.0
velocity: [0.0, 0.0]
