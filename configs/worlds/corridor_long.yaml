# A long corridor (12 x 4.2 m) with the circle at one end and pillars along both walls.
name: corridor_long
description: "12 x 4.2 m corridor, 1.1 m circle at one end, pillars along the walls"
center: [3.5, 0.1]
circle_radius_m: 1.1
first_angle_deg: -90.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[-6.0, -2.1], [6.0, -2.1], [6.0, 2.1], [-6.0, 2.1]]
  - {type: circle, label: pillar_1, center: [-2.0, 1.8], radius: 0.15}
  - {type: circle, label: pillar_2, center: [0.0, -1.8], radius: 0.15}
  - {type: circle, label: pillar_3, center: [-4.0, -1.8], radius: 0.15}
  - {type: box, label: box_1, center: [-4.5, 0.0], size: [0.6, 0.6], angle_deg: 30.0}
  - {type: circle, label: bin, center: [3.6, 0.2], radius: 0.12}
suite:
  split: holdout
  cases:
    - {robots: 3, seed: 23}
