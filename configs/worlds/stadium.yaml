# A stadium-shaped hall: two straight walls joined by half-round ends (13 x 7 m), the 1.8 m
# circle off the middle.
name: stadium
description: "Stadium hall (straight sides, round ends), 1.8 m circle off the middle, six robots"
center: [0.5, 0.3]
circle_radius_m: 1.8
first_angle_deg: -90.0
objects:
  - {type: segment, label: wall, a: [-3.0, -3.5], b: [3.0, -3.5]}
  - {type: segment, label: wall, a: [-3.0, 3.5], b: [3.0, 3.5]}
  - {type: arc, label: wall, center: [3.0, 0.0], radius: 3.5, start_deg: -90.0, end_deg: 90.0}
  - {type: arc, label: wall, center: [-3.0, 0.0], radius: 3.5, start_deg: 90.0, end_deg: 270.0}
  - {type: chair, label: chair_1, center: [0.8, 0.5], angle_deg: 30.0}
  - {type: box, label: box_1, center: [0.0, -0.2], size: [0.3, 0.3], angle_deg: 10.0}
  - {type: box, label: box_2, center: [-4.5, 1.0], size: [0.7, 0.5]}
  - {type: circle, label: pillar_1, center: [4.5, -1.5], radius: 0.25}
suite:
  split: holdout
  cases:
    - {robots: 6, seed: 30}
