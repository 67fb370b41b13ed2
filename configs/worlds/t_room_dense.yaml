# A T-shaped room lying on its side (the bar on the left), the circle in the stem, cluttered
# inside the circle and in the bar's wings.
name: t_room_dense
description: "T-shaped room, 1.3 m circle in the stem, dense clutter inside and in the wings"
center: [0.8, 0.0]
circle_radius_m: 1.3
first_angle_deg: 0.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[-4.0, -5.0], [-1.0, -5.0], [-1.0, -2.3], [5.0, -2.3], [5.0, 2.3], [-1.0, 2.3],
             [-1.0, 5.0], [-4.0, 5.0]]
  - {type: chair, label: chair_1, center: [0.9, 0.1], angle_deg: 35.0}
  - {type: box, label: box_1, center: [0.5, -0.3], size: [0.25, 0.2]}
  - {type: circle, label: bin, center: [1.2, 0.35], radius: 0.1}
  - {type: box, label: box_2, center: [-2.5, 3.8], size: [0.8, 0.5], angle_deg: 10.0}
  - {type: chair, label: chair_2, center: [-2.8, -3.5], angle_deg: 60.0}
  - {type: circle, label: pillar_1, center: [-3.4, 0.5], radius: 0.2}
  - {type: box, label: box_3, center: [4.4, 1.7], size: [0.6, 0.6]}
suite:
  split: holdout
  cases:
    - {robots: 3, seed: 31}
