# A corridor-like room, 10 x 4 m: the circle nearly touches both long walls and sits towards
# one end; boxes and a bin stand along the far walls, a small box at the centre.
name: corridor
description: "10 x 4 m corridor, circle of 1 m near one end, sparse clutter along the walls"
center: [-2.0, 0.0]
circle_radius_m: 1.0
first_angle_deg: -90.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[-5.0, -2.0], [5.0, -2.0], [5.0, 2.0], [-5.0, 2.0]]
  - {type: box, label: box_1, center: [-1.95, 0.05], size: [0.30, 0.22], angle_deg: 20.0}
  - {type: box, label: box_2, center: [2.5, 1.6], size: [0.6, 0.3]}
  - {type: circle, label: bin, center: [3.8, -1.5], radius: 0.18}
suite:
  split: tune
  cases:
    - {robots: 2, seed: 4, subsets: [smoke]}
    - {robots: 4, seed: 5}
