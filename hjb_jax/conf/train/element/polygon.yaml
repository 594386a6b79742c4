# A non-convex U shape (opening toward +y).
kind: polygon
vertices: [[-2.0, -1.5], [2.0, -1.5], [2.0, 1.5], [1.0, 1.5], [1.0, -0.5], [-1.0, -0.5], [-1.0, 1.5], [-2.0, 1.5]]
velocity: [0.0, 0.0]
