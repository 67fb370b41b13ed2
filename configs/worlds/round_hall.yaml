# A round hall, 8 m across: a curved wall the lidar sees the same from everywhere (no
# corners), the circle off the hall's middle, a chair and a box inside, a pillar outside.
name: round_hall
description: "Round hall (radius 4 m), circle of 2 m off the middle, light clutter"
center: [0.6, -0.4]
circle_radius_m: 2.0
first_angle_deg: -90.0
objects:
  - {type: arc, label: wall, center: [0.0, 0.0], radius: 4.0}
  - {type: chair, label: chair_1, center: [0.9, -0.2], angle_deg: -30.0}
  - {type: box, label: box_1, center: [0.0, 0.0], size: [0.4, 0.3], angle_deg: 35.0}
  - {type: circle, label: pillar_1, center: [-2.9, 1.5], radius: 0.25}
suite:
  split: tune
  cases:
    - {robots: 3, seed: 8}
    - {robots: 6, seed: 9}
