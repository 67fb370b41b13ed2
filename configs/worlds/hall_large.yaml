# A large, nearly empty hall (11 x 10 m) and the widest circle (2.5 m), off the middle: few
# features within the lidar's useful range.
name: hall_large
description: "11 x 10 m hall, 2.5 m circle off the middle, one chair and one pillar"
center: [-1.2, 0.8]
circle_radius_m: 2.5
first_angle_deg: 90.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[-5.5, -5.0], [5.5, -5.0], [5.5, 5.0], [-5.5, 5.0]]
  - {type: chair, label: chair_1, center: [-0.9, 1.2], angle_deg: 0.0}
  - {type: circle, label: pillar_1, center: [3.5, -3.0], radius: 0.3}
suite:
  split: holdout
  cases:
    - {robots: 4, seed: 32}
    - {robots: 2, seed: 33}
