# A small round room (radius 2.4 m) and a tight 1 m circle: the wall is close all round.
name: round_small
description: "Round room (radius 2.4 m), 1 m circle, a box inside and a pillar outside"
center: [0.2, 0.1]
circle_radius_m: 1.0
first_angle_deg: -90.0
objects:
  - {type: arc, label: wall, center: [0.0, 0.0], radius: 2.4}
  - {type: box, label: box_1, center: [0.25, 0.15], size: [0.3, 0.2], angle_deg: 40.0}
  - {type: circle, label: pillar_1, center: [-1.6, -1.2], radius: 0.15}
suite:
  split: holdout
  cases:
    - {robots: 3, seed: 28}
    - {robots: 5, seed: 29}
