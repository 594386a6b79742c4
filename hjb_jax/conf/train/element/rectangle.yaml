kind: rectangle
width: 4.0
height: 2.0
velocity: [0.0, 0.0]
