# An L-shaped room the other way round (the lower left quarter missing), the circle in the
# larger part near the inner corner.
name: l_room_mirror
description: "L-shaped room, lower left quarter missing, 1.5 m circle near the inner corner"
center: [1.6, 0.9]
circle_radius_m: 1.5
first_angle_deg: 120.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[-1.0, -3.5], [4.5, -3.5], [4.5, 3.5], [-4.5, 3.5], [-4.5, 0.0], [-1.0, 0.0]]
  - {type: chair, label: chair_1, center: [1.9, 1.0], angle_deg: -20.0}
  - {type: box, label: box_1, center: [-3.3, 1.8], size: [0.6, 0.4], angle_deg: 5.0}
  - {type: box, label: box_2, center: [3.5, -2.5], size: [0.4, 0.7]}
suite:
  split: holdout
  cases:
    - {robots: 4, seed: 21}
    - {robots: 2, seed: 22}
