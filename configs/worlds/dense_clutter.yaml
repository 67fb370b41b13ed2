# A cluttered room: chairs, boxes and a bin inside the circle, boxes, pillars and a chair
# between the circle and the walls.
name: dense_clutter
description: "8 x 7 m room, 1.8 m circle, eleven objects inside and outside the circle"
center: [0.3, 0.2]
circle_radius_m: 1.8
first_angle_deg: -90.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[-4.0, -3.5], [4.0, -3.5], [4.0, 3.5], [-4.0, 3.5]]
  - {type: chair, label: chair_1, center: [0.9, 0.5], angle_deg: 20.0}
  - {type: chair, label: chair_2, center: [-0.2, 0.9], angle_deg: -10.0}
  - {type: chair, label: chair_3, center: [0.1, -0.5], angle_deg: 45.0}
  - {type: box, label: box_1, center: [-0.4, 0.0], size: [0.30, 0.22], angle_deg: 15.0}
  - {type: box, label: box_2, center: [0.9, -0.3], size: [0.3, 0.3]}
  - {type: circle, label: bin, center: [0.5, 1.0], radius: 0.12}
  - {type: box, label: box_3, center: [3.2, 2.7], size: [0.8, 0.6]}
  - {type: box, label: box_4, center: [-3.2, -2.8], size: [0.6, 0.6], angle_deg: 20.0}
  - {type: box, label: box_5, center: [3.3, -2.6], size: [0.5, 0.9]}
  - {type: circle, label: pillar_1, center: [-3.0, 2.5], radius: 0.2}
  - {type: chair, label: chair_4, center: [-3.1, 0.3], angle_deg: 0.0}
suite:
  split: tune
  cases:
    - {robots: 5, seed: 13}
    - {robots: 3, seed: 14}
