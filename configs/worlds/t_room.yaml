# A T-shaped room: the circle sits where the stem meets the bar, so two wings open beside it.
name: t_room
description: "T-shaped room, circle at the junction, a chair inside and a box in one wing"
center: [0.0, 0.8]
circle_radius_m: 1.5
first_angle_deg: -90.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[-2.2, -3.5], [2.2, -3.5], [2.2, 1.0], [5.5, 1.0], [5.5, 4.0], [-5.5, 4.0],
             [-5.5, 1.0], [-2.2, 1.0]]
  - {type: chair, label: chair_1, center: [0.3, 0.6], angle_deg: 5.0}
  - {type: box, label: box_1, center: [4.5, 2.5], size: [0.5, 0.5], angle_deg: 30.0}
suite:
  split: tune
  cases:
    - {robots: 3, seed: 11}
    - {robots: 2, seed: 12}
