kind: random_polygon
n_vertices: 8
radius: 2.0
polygon_seed: 0
velocity: [0.0, 0.0]
