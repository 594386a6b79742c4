# A 4x2 car driving along +x at 0.8 (MATH.md Eq. 9; the paper's street-crossing traffic).
kind: rectangle
width: 4.0
height: 2.0
velocity: [0.8, 0.0]
role: obstacle
